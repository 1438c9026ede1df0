"""Regenerate the README's pictures: docs/frame.png and docs/viewer.png.

    .venv/bin/python docs/make_images.py

``frame.png`` is the labelled ``rgb_array`` frame of step 40 of the ``stigmergy`` evaluation run
on paper map 0 (shared per-layer scale, as in a replay); ``viewer.png`` is a headless Chromium
(Debian's ``chromium`` and ``chromium-driver``) screenshot of that run's HTML viewer at the same
step, showing the coverage layer.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from PIL import Image

from stigmarl.config import preset
from stigmarl.replay import make_spec, replay_frames, simulate, write_html

DOCS = Path(__file__).resolve().parent
STEP = 40


def main() -> None:
    spec = make_spec("stigmergy", preset("paper"), map_index=0)
    ep = simulate(spec, every=STEP)  # kept steps 0, STEP, 2 STEP, ...
    frame = list(replay_frames(ep, cell_px=6))[1]
    Image.fromarray(frame).save(DOCS / "frame.png", optimize=True)

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    with tempfile.TemporaryDirectory() as tmp:
        page = write_html(simulate(spec), Path(tmp) / "run.html")
        opts = webdriver.ChromeOptions()
        opts.binary_location = "/usr/bin/chromium"
        for arg in (
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1560,900",
            f"--user-data-dir={tmp}/profile",
        ):
            opts.add_argument(arg)
        drv = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
        try:
            drv.get(page.as_uri())
            for _ in range(200):
                if drv.execute_script("return !!(window.viewer && window.viewer.ready)"):
                    break
                time.sleep(0.05)
            drv.execute_script(f"window.viewer.seek({STEP}); window.viewer.setLayer('coverage')")
            drv.save_screenshot(str(Path(tmp) / "shot.png"))
        finally:
            drv.quit()
        Image.open(Path(tmp) / "shot.png").convert("RGB").save(DOCS / "viewer.png", optimize=True)
    for name in ("frame.png", "viewer.png"):
        print(f"{DOCS / name}: {(DOCS / name).stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
