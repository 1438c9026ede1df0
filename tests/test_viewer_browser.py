"""The HTML replay viewer in a real browser: Debian's headless Chromium driven by Selenium
through the system ChromeDriver (``make test`` installs both with apt-get when missing).

Skips only when the Chromium binary is absent; a missing ChromeDriver next to an installed
Chromium is a failure, not a skip.
"""

from __future__ import annotations

import csv
import shutil
import time
from pathlib import Path

import pytest

from stigmarl.cli import main
from tests.helpers import argv

CHROMIUM = shutil.which("chromium") or (
    "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
)
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="no chromium binary (Debian package 'chromium'; `make test` installs it with "
        "apt-get as root, together with 'chromium-driver')",
    ),
]

MAP, SEED = 1, 1  # evaluation map and policy seed replayed (of --maps 3 --seeds 2)


def _wait(predicate, timeout: float = 20.0, step: float = 0.05):
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > end:
            return value
        time.sleep(step)


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    assert Path(CHROMEDRIVER).exists(), (
        f"chromium is installed but chromedriver is not ({CHROMEDRIVER}); install Debian's "
        "'chromium-driver'"
    )
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    profile = tmp_path_factory.mktemp("chromium-profile")
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=1400,1000",
        f"--user-data-dir={profile}",
    ):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    drv.set_page_load_timeout(60)
    yield drv
    drv.quit()


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> dict:
    """``evaluate`` of random on 3 smoke maps x 2 policy seeds (local comm, dropout 0.25), and
    the HTML replay of the run (policy seed 1, map 1), whose coverage ends below 100 %."""
    root = tmp_path_factory.mktemp("viewer")
    args = ["--method", "random", "--preset", "smoke", "--comm", "local", "--dropout", "0.25"]
    ev = ["evaluate", *args, "--maps", "3", "--seeds", "2", "--out", str(root / "ev")]
    assert main(ev) == 0
    rows = list(csv.DictReader((root / "ev" / "episodes.csv").open()))
    (row,) = [r for r in rows if (int(r["run_seed"]), int(r["map_index"])) == (SEED, MAP)]
    assert float(row["coverage_pct"]) < 100.0  # a final value that says something
    html = root / "run.html"
    assert (
        main(
            ["replay", *args, *argv("--maps 3 --map-index", MAP, "--run-seed", SEED, "--out", html)]
        )
        == 0
    )
    return {"html": html, "row": row}


def _open(driver, path: Path) -> None:
    driver.get(path.resolve().as_uri())
    ok = _wait(
        lambda: driver.execute_script(
            "return !!(window.viewer && (window.viewer.ready || window.viewer.error))"
        )
    )
    assert ok, "the viewer did not start"
    assert driver.execute_script("return window.viewer.error") is None


def _errors(driver) -> list:
    return [e for e in driver.get_log("browser") if e.get("level") in ("SEVERE", "ERROR")]


def _state(driver) -> dict:
    return driver.execute_script("return window.viewer.state()")


def _canvas(driver) -> str:
    return driver.execute_script("return document.getElementById('view').toDataURL()")


def test_page_loads_without_console_errors(driver, smoke_run) -> None:
    driver.get_log("browser")  # drop anything logged before
    _open(driver, smoke_run["html"])
    assert _errors(driver) == []
    state = _state(driver)
    assert state["step"] == 0 and state["maxStep"] == 60 and state["nVictims"] == 4
    assert len(state["positions"]) == 3 and state["actions"] == [None, None, None]
    assert driver.find_element("id", "step").text == "0 / 60"
    assert driver.title.startswith(f"stigmarl replay: random, map {MAP}, seed {SEED}")
    assert f"policy seed {SEED} " in driver.find_element("id", "runinfo").text  # a rule's seed


def test_play_advances_the_step_counter(driver, smoke_run) -> None:
    from selenium.webdriver.support.ui import Select

    _open(driver, smoke_run["html"])
    # 5 steps/s: the 60 steps last 12 s, so a slow host's pause below still finds it playing
    Select(driver.find_element("id", "speed")).select_by_value("5")
    driver.find_element("id", "play").click()
    assert _wait(lambda: _state(driver)["step"] > 0, timeout=10)
    text = driver.find_element("id", "step").text
    assert int(text.split(" / ")[0]) > 0
    # pause (a click on a finished replay would play it again: a host stalled past 12 s)
    driver.execute_script(
        "if (window.viewer.state().playing) document.getElementById('play').click()"
    )
    if _state(driver)["step"] == 60:
        driver.find_element("id", "prev").click()  # (so the step button below can move)
    paused = _state(driver)
    assert paused["playing"] is False
    time.sleep(0.3)
    assert _state(driver)["step"] == paused["step"]
    # step buttons move one step and show each drone's action in that step
    driver.find_element("id", "next").click()
    after = _state(driver)
    assert after["step"] == paused["step"] + 1
    assert all(a in ("N", "S", "W", "E", "HOVER") for a in after["actions"])
    assert _errors(driver) == []


def test_scrub_to_the_last_step_shows_the_episodes_csv_coverage(driver, smoke_run) -> None:
    from selenium.webdriver.common.keys import Keys

    _open(driver, smoke_run["html"])
    scrub = driver.find_element("id", "scrub")
    scrub.click()
    scrub.send_keys(Keys.END)  # the range input's own keyboard scrubbing to its maximum
    assert _wait(lambda: _state(driver)["step"] == 60, timeout=5)
    state = _state(driver)
    want = float(smoke_run["row"]["coverage_pct"])
    assert state["coverage"] == want
    assert driver.find_element("id", "coverage").text == f"{want:.2f} %"
    found = round(float(smoke_run["row"]["victims_pct"]) * 4 / 100)
    assert state["victimsFound"] == found
    assert driver.find_element("id", "victims").text == f"{found} / 4"
    # and scrubbing back
    scrub.send_keys(Keys.HOME)
    assert _wait(lambda: _state(driver)["step"] == 0, timeout=5)


def test_layer_switch_and_toggles_change_the_canvas(driver, smoke_run) -> None:
    from selenium.webdriver.support.ui import Select

    _open(driver, smoke_run["html"])
    # a step with at least one comm link up (local comm, dropout 0.25)
    t = driver.execute_script(
        "for (let t = 30; t <= 60; t++) if (window.viewer.linkCount(t) > 0) return t; return -1;"
    )
    assert t >= 0
    driver.execute_script(f"window.viewer.seek({t})")
    assert _state(driver)["linkCount"] > 0
    before = _canvas(driver)
    Select(driver.find_element("id", "layer")).select_by_value("victim")
    assert _state(driver)["layer"] == "victim"
    victim = _canvas(driver)
    assert victim != before
    Select(driver.find_element("id", "layer")).select_by_value("comm")
    assert _canvas(driver) not in (before, victim)
    Select(driver.find_element("id", "layer")).select_by_value("coverage")
    assert _canvas(driver) == before  # drawing is a pure function of the state
    driver.find_element("id", "sensing").click()
    assert _state(driver)["sensing"] is False
    no_sensing = _canvas(driver)
    assert no_sensing != before
    driver.find_element("id", "links").click()
    assert _state(driver)["links"] is False
    assert _canvas(driver) != no_sensing
    driver.find_element("id", "sensing").click()
    driver.find_element("id", "links").click()
    assert _canvas(driver) == before
    assert _errors(driver) == []


def test_large_preset_replay_opens(driver, tmp_path) -> None:
    """The large preset (100 x 100, 50 drones, 1,000 steps) opens and plays; sizes printed."""
    out = tmp_path / "large.html"
    start = time.perf_counter()
    assert main(["replay", "--method", "stigmergy", "--preset", "large", "--out", str(out)]) == 0
    written = time.perf_counter() - start
    start = time.perf_counter()
    _open(driver, out)
    opened = time.perf_counter() - start
    state = _state(driver)
    assert state["maxStep"] == 1000 and len(state["positions"]) == 50
    draw = driver.execute_script(
        "const t0 = performance.now();"
        "for (let t = 0; t < 200; t++) window.viewer.seek(t * 5);"
        "return (performance.now() - t0) / 200;"
    )
    driver.execute_script("window.viewer.seek(1000)")
    assert _state(driver)["step"] == 1000
    assert _errors(driver) == []
    print(
        f"\nlarge html: {out.stat().st_size / 1e6:.2f} MB, written in {written:.1f} s, opened "
        f"in {opened:.1f} s, {draw:.1f} ms per drawn step"
    )


def test_a_fault_replay_crosses_out_failed_drones(driver, tmp_path) -> None:
    out = tmp_path / "faults.html"
    words = "replay --method random --preset smoke --maps 2 --map-index 1 --out"
    faults = ["--set", "false_alarm_rate=0.05", "--set", "failure_schedule=[[3,0]]"]
    assert main([*argv(words, out), *faults]) == 0
    _open(driver, out)
    assert _errors(driver) == []
    failed = [int(c) for c in _page_colour(driver, "drone_failed")]

    def has_colour(step: int) -> bool:
        return _pixels(driver, step, failed) > 0

    assert not has_colour(2) and has_colour(3) and has_colour(60)
    assert "failed at step 3" in driver.find_element("id", "drones").text
    legend = driver.find_element("id", "legend").text
    assert "failed drone" in legend and "false alarm" in legend
    assert _errors(driver) == []


def _pixels(driver, step: int, colour: list) -> int:
    """How many pixels of the canvas have ``colour`` (RGB) at ``step``."""
    driver.execute_script(f"window.viewer.seek({step})")
    return driver.execute_script(
        "const c = document.getElementById('view'), g = c.getContext('2d');"
        "const d = g.getImageData(0, 0, c.width, c.height).data, f = arguments[0];"
        "let n = 0;"
        "for (let k = 0; k < d.length; k += 4)"
        "  if (d[k] === f[0] && d[k + 1] === f[1] && d[k + 2] === f[2]) n++;"
        "return n;",
        [int(c) for c in colour],
    )


def _page_colour(driver, name: str) -> list:
    return driver.execute_script(
        "return JSON.parse(document.getElementById('replay-data').textContent).meta.colors"
        f"[{name!r}]"
    )


@pytest.mark.parametrize(
    "links", [["--set", "link_model=gilbert_elliott"], ["--dropout", "0.5"]], ids=["ge", "iid"]
)
def test_a_replay_where_links_fail_draws_the_links_that_are_down(driver, tmp_path, links) -> None:
    out = tmp_path / "links.html"
    words = "replay --method stigmergy --preset smoke --comm local --out"
    assert main([*argv(words, out), *links]) == 0
    _open(driver, out)
    driver.execute_script("window.viewer.seek(30)")
    assert "link down (in range)" in driver.find_element("id", "legend").text
    down = _page_colour(driver, "comm_link_down")
    assert max(_pixels(driver, t, down) for t in range(0, 61, 3)) > 0  # drawn on the canvas
    assert _errors(driver) == []


def test_a_delayed_replay_draws_the_delayed_links(driver, tmp_path) -> None:
    out = tmp_path / "delay.html"
    words = "replay --method stigmergy --preset smoke --comm local --out"
    assert main([*argv(words, out), "--set", "comm_delay=2"]) == 0
    _open(driver, out)
    driver.execute_script("window.viewer.seek(30)")
    assert "link up, map delayed" in driver.find_element("id", "legend").text
    delayed = _page_colour(driver, "comm_link_delayed")
    assert max(_pixels(driver, t, delayed) for t in range(0, 61, 3)) > 0
    assert _errors(driver) == []
