"""Replays (stigmarl.replay, ``stigmarl replay``): exact re-simulation of evaluation runs, the
.npz record, GIF / MP4 / HTML outputs, and one-line errors with exit code 2 on bad input."""

from __future__ import annotations

import base64
import csv
import json
import re
import time
import zlib
from pathlib import Path

import imageio.v2 as iio
import numpy as np
import pytest

from stigmarl.cli import main
from stigmarl.config import EnvConfig, preset
from stigmarl.evaluation import eval_world, evaluate
from stigmarl.io import sha256_file
from stigmarl.render import frame_layout
from stigmarl.replay import (
    FAULT_RECORD_KEYS,
    GIF_HEAT_LEVELS,
    RECORD_KEYS,
    ReplaySpec,
    auto_every,
    html_data,
    html_text,
    load_record,
    make_spec,
    quantise_fields,
    replay_frames,
    save_record,
    simulate,
    write_gif,
    write_mp4,
)
from stigmarl.rollout import run_episode
from stigmarl.seeding import FAULT_STREAMS, stream
from stigmarl.training import ModelError, TrainConfig, load_model, train
from tests.helpers import argv

SMOKE = preset("smoke")


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """Two small trained models on the smoke preset: hybrid (seed 3) and rl_only (seed 1)."""
    root = tmp_path_factory.mktemp("models")
    out = {}
    for method, seed in (("hybrid", 3), ("rl_only", 1)):
        out[method] = root / method
        train(method, seed, SMOKE, TrainConfig(episodes=40, checkpoint_every=40), out[method])
    return out


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize(
    "method,comm,dropout,seed",
    [
        ("random", "global", 0.0, 0),
        ("frontier", "global", 0.0, 1),
        ("stigmergy", "global", 0.0, 2),
        ("frontier", "local", 0.5, 0),
        ("stigmergy", "local", 0.25, 1),
    ],
)
def test_replay_is_the_evaluation_run(method, comm, dropout, seed) -> None:
    ev = evaluate(method, SMOKE, maps=3, eval_seed=5, seeds=[seed], comm=comm, dropout=dropout)
    for k in range(3):
        spec = make_spec(
            method, SMOKE, map_index=k, eval_seed=5, run_seed=seed, comm=comm, dropout=dropout
        )
        ep = simulate(spec)
        assert ep.metrics == ev.records[k]
        assert ep.coverage[1:].tobytes() == ev.curves[k].tobytes()
        assert ep.coverage[-1] == ev.records[k]["coverage_pct"]
        res = run_episode(
            SMOKE,
            eval_world(SMOKE, 5, k),
            method,
            policy_rng=stream(5, "policy", seed, k),
            comm_rng=stream(5, "comm", seed, k),
            comm=comm,
            dropout=dropout,
            trace=True,
        )
        np.testing.assert_array_equal(ep.positions, res.positions)
        np.testing.assert_array_equal(ep.actions, res.actions)


@pytest.mark.parametrize("method", ["hybrid", "rl_only"])
def test_learned_replay_is_the_evaluation_run(models, method) -> None:
    model = load_model(models[method])
    ev = evaluate(method, SMOKE, model=model, maps=2, eval_seed=0)
    for k in range(2):
        ep = simulate(make_spec(method, SMOKE, model=model, map_index=k))
        assert ep.spec.run_seed == model.run_seed
        assert ep.metrics == ev.records[k]
        assert ep.coverage[1:].tobytes() == ev.curves[k].tobytes()


def test_episode_views_are_consistent() -> None:
    ep = simulate(make_spec("frontier", SMOKE, map_index=1), every=7)
    T = SMOKE.max_steps
    assert ep.field_steps.tolist() == [*range(0, T + 1, 7), T]
    assert ep.fields.shape == (len(ep.field_steps), 4, 12, 12) and ep.fields.dtype == np.float32
    found = ep.victims_found()
    assert found.shape == (T + 1,) and (np.diff(found) >= 0).all()
    assert found[-1] / len(ep.world.victims) * 100.0 == ep.metrics["victims_pct"]
    n_free = int((ep.world.kinds != 1).sum())
    for t in (0, 10, T):
        assert ep.covered(t).sum() / n_free * 100.0 == pytest.approx(ep.coverage[t], abs=1e-12)
    # the field scale is the maximum over every step, not only the kept ones
    kept_max = ep.fields.reshape(len(ep.fields), 4, -1).max(axis=(0, 2))
    assert (ep.field_max.astype(np.float32) >= kept_max).all()
    assert ep.field_max[1] > kept_max[1]  # here a victim-layer peak falls between kept steps
    # link matrix: the pairs within comm radius at the start positions (global comm)
    p = ep.positions[0]
    d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    within = np.triu(d <= SMOKE.comm_radius, k=1)
    np.testing.assert_array_equal(ep.link_matrix(0), within)


def test_auto_every() -> None:
    paper, large = preset("paper"), preset("large")
    assert auto_every(paper, "html") == 1 and auto_every(large, "html") == 1
    assert auto_every(paper, "mp4") == 1 and auto_every(large, "mp4") == 1
    assert auto_every(paper, "gif") == 2 and auto_every(large, "gif") == 4
    assert auto_every(SMOKE, "gif") == 1
    huge = EnvConfig(height=200, width=200, max_steps=1000)
    k = auto_every(huge, "html")
    assert k == 4  # 251 kept steps x 4 x 200 x 200 <= 48e6 cells, 3 would be 335
    with pytest.raises(ValueError, match="format"):
        auto_every(paper, "png")


# ---------------------------------------------------------------------- the record
def test_record_contents_and_determinism(tmp_path) -> None:
    ep = simulate(
        make_spec(
            "stigmergy", SMOKE, map_index=2, eval_seed=1, run_seed=4, comm="local", dropout=0.5
        ),
        every=3,
    )
    a = save_record(ep, tmp_path / "a.npz")
    b = save_record(simulate(ep.spec, every=3), tmp_path / "b.npz")
    assert sha256_file(a) == sha256_file(b)  # same run, same bytes
    rec = load_record(a)
    assert set(RECORD_KEYS) <= set(rec)
    T, n, v = SMOKE.max_steps, SMOKE.n_drones, SMOKE.n_victims
    assert rec["positions"].shape == (T + 1, n, 2) and rec["positions"].dtype == np.int16
    assert rec["actions"].shape == (T, n) and rec["actions"].dtype == np.int8
    assert rec["detected"].shape == (T + 1, v) and rec["detected"].dtype == bool
    assert rec["coverage_pct"].shape == (T + 1,)
    assert rec["links"].shape == (T + 1, n * (n - 1) // 2)
    assert rec["fields"].dtype == np.uint8 and rec["fields"].shape[1:] == (4, 12, 12)
    np.testing.assert_array_equal(rec["field_steps"], ep.field_steps)
    np.testing.assert_array_equal(rec["fields"], quantise_fields(ep.fields, ep.field_max))
    assert np.abs(rec["fields_float"] - ep.fields).max() <= ep.field_max.max() / 255 * 0.51
    assert rec["method"] == "stigmergy" and rec["comm"] == "local" and rec["dropout"] == 0.5
    assert (rec["eval_seed"], rec["run_seed"], rec["map_index"], rec["every"]) == (1, 4, 2, 3)
    assert rec["meta"]["metrics"] == ep.metrics
    assert EnvConfig(**rec["config"]) == SMOKE
    assert rec["meta"]["streams"]["policy"] == "stream(1, 'policy', 4, 2)"
    assert rec["detected"][-1].sum() == rec["victims_found"][-1]
    f32 = load_record(save_record(ep, tmp_path / "c.npz", fields_dtype="float32"))
    assert f32["fields"].dtype == np.float32
    np.testing.assert_array_equal(f32["fields"], ep.fields)


# ---------------------------------------------------------------------- GIF / MP4
def test_gif_decodes_with_the_expected_frames(tmp_path) -> None:
    ep = simulate(make_spec("frontier", SMOKE, map_index=0), every=4)
    path = write_gif(ep, tmp_path / "r.gif", cell_px=6, fps=10)
    frames = iio.mimread(path)
    lay = frame_layout((12, 12), 6, caption=True)
    assert len(frames) == len(ep.field_steps) == 16
    assert all(f.shape[:2] == (lay.height, lay.width) for f in frames)
    # the first decoded frame is the first rendered frame (fixed palette: exact colours)
    first = next(replay_frames(ep, 6, GIF_HEAT_LEVELS))
    np.testing.assert_array_equal(frames[0][..., :3], first)


def test_an_ffmpeg_failure_is_one_error_with_its_last_line(tmp_path, monkeypatch, capfd) -> None:
    from stigmarl.replay import video

    ep = simulate(make_spec("random", SMOKE))
    monkeypatch.setattr(video, "_FFMPEG_ARGS", video._FFMPEG_ARGS.replace("libx264", "nonesuch"))
    target = tmp_path / "r.mp4"
    with pytest.raises(OSError) as info:
        write_mp4(ep, target, cell_px=2)
    assert info.value.filename == str(target)
    # ffmpeg says more (the unknown encoder's name, then the failure); its last line is kept
    # (here "Error opening output files: Encoder not found"; the words depend on its version)
    reason = info.value.strerror
    assert reason.startswith("ffmpeg failed: ") and len(reason) > 20 and "\n" not in reason
    assert capfd.readouterr().err == ""  # ffmpeg's own output was captured, not shown
    assert list(tmp_path.iterdir()) == []  # no temp file left


def test_mp4_decodes_with_the_expected_frames(tmp_path) -> None:
    ep = simulate(make_spec("stigmergy", SMOKE, map_index=1))
    path = write_mp4(ep, tmp_path / "r.mp4", cell_px=5, fps=20)
    lay = frame_layout((12, 12), 5, caption=True)
    even = (lay.height + lay.height % 2, lay.width + lay.width % 2)
    with iio.get_reader(path, format="FFMPEG") as reader:
        assert reader.count_frames() == SMOKE.max_steps + 1
        assert tuple(reader.get_meta_data()["size"]) == (even[1], even[0])
        frame = reader.get_data(0)
    assert frame.shape == (*even, 3)
    # lossy, but close to the rendered first frame
    first = next(replay_frames(ep, 5)).astype(float)
    assert np.abs(frame[: lay.height, : lay.width].astype(float) - first).mean() < 12


# ---------------------------------------------------------------------- HTML
def _page_data(text: str) -> dict:
    m = re.search(r'<script type="application/json" id="replay-data">(.*?)</script>', text, re.S)
    assert m is not None
    return json.loads(m.group(1))


def _array(spec: dict) -> np.ndarray:
    raw = zlib.decompress(base64.b64decode(spec["zlib"]))
    return np.frombuffer(raw, dtype=np.dtype(spec["dtype"]).newbyteorder("<")).reshape(
        spec["shape"]
    )


def test_html_is_self_contained_and_carries_the_run() -> None:
    ep = simulate(make_spec("frontier", SMOKE, map_index=2, comm="local", dropout=0.5))
    text = html_text(ep)
    for needle in ("http://", "https://", "<script src", "<link", "@import", "url("):
        assert needle not in text, needle
    data = _page_data(text)
    assert data == json.loads(json.dumps(html_data(ep)))
    assert data["coverage"] == ep.coverage.tolist()
    assert data["meta"]["metrics"] == ep.metrics
    assert data["meta"]["trained"] is False  # the viewer then says "policy seed"
    arr = {k: _array(v) for k, v in data["arrays"].items()}
    np.testing.assert_array_equal(arr["positions"], ep.positions)
    np.testing.assert_array_equal(arr["actions"], ep.actions)
    np.testing.assert_array_equal(arr["covered_step"], ep.covered_step)
    np.testing.assert_array_equal(arr["victim_step"], ep.victim_step)
    np.testing.assert_array_equal(arr["fields"], quantise_fields(ep.fields, ep.field_max))
    bits = np.unpackbits(arr["links"], axis=1, bitorder="little")[:, : ep.links.shape[1]]
    np.testing.assert_array_equal(bits.astype(bool), ep.links)


# ---------------------------------------------------------------------- command line
@pytest.mark.parametrize("ext", ["html", "gif", "mp4"])
def test_cli_replay_writes_file_and_record(capsys, tmp_path, ext) -> None:
    out = tmp_path / f"run.{ext}"
    code, stdout, err = _run(
        capsys, *argv("replay --method frontier --preset smoke --map-index 1 --seed 2 --out", out)
    )
    assert code == 0 and err == ""
    assert out.is_file() and (tmp_path / "run.npz").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, "run.npz"])
    assert "replayed frontier" in stdout and str(out) in stdout
    rec = load_record(tmp_path / "run.npz")
    ev = evaluate("frontier", SMOKE, maps=2, eval_seed=2)
    assert rec["meta"]["metrics"] == ev.records[1]
    # an existing output is refused without --force, kept byte for byte
    before = out.read_bytes()
    code, _, err = _run(capsys, "replay", "--method", "frontier", "--preset", "smoke", "--out", out)
    assert code == 2 and "exists" in err and err.count("\n") == 1
    assert out.read_bytes() == before
    code, _, _ = _run(
        capsys,
        *argv(
            "replay --method frontier --preset smoke --map-index 1 --seed 2 --out", out, "--force"
        ),
    )
    assert code == 0


def test_cli_replay_of_a_learned_model_matches_evaluate_csv(capsys, tmp_path, models) -> None:
    ev_dir = tmp_path / "ev"
    code, _, _ = _run(
        capsys,
        *argv("evaluate --method hybrid --model", models["hybrid"], "--maps 3 --out", ev_dir),
    )
    assert code == 0
    rows = list(csv.DictReader((ev_dir / "episodes.csv").open()))
    out = tmp_path / "h.html"
    code, _, err = _run(
        capsys,
        *argv("replay --method hybrid --model", models["hybrid"], "--map-index 2 --out", out),
    )
    assert code == 0, err
    rec = load_record(tmp_path / "h.npz")
    assert rec["run_seed"] == 3
    assert rec["coverage_pct"][-1] == float(rows[2]["coverage_pct"])
    assert repr(rec["meta"]["metrics"]["team_return"]) == rows[2]["team_return"]


def _bad_cases(models: dict[str, Path]) -> list[tuple[list[str], str]]:
    h, r = models["hybrid"], models["rl_only"]
    gif, html = "--out {out}/r.gif", "--out {out}/r.html"
    return [
        (argv("--method frontier --preset smoke --out {out}/r.png"), "extension"),
        (argv("--method frontier --preset smoke --out {out}/r"), "extension"),
        (argv("--method planner --preset smoke", gif), "method"),
        (argv("--method frontier --preset smoke --map-index 30", gif), "out of range"),
        (argv("--method frontier --preset smoke --map-index -1", gif), "non-negative"),
        (argv("--method frontier --preset smoke --maps 3 --map-index 3", gif), "0 .. 2"),
        (argv("--method hybrid --preset smoke", html), "needs a trained"),
        (argv("--method frontier --model", h, html), "takes no model"),
        (argv("--method rl_only --model", h, html), "trained for 'hybrid'"),
        (argv("--method hybrid --model", r, html), "trained for 'rl_only'"),
        (argv("--method hybrid --model", h, "--preset paper", html), "differs"),
        (argv("--method hybrid --model", h, "--preset smoke --set n_drones=4", html), "differs"),
        (argv("--method hybrid --model", h, "--run-seed 0", html), "seed 3"),
        (argv("--method hybrid --model {out}/nothing", html), "manifest"),
        (
            argv("--method frontier --preset smoke --dropout 0.5", gif),
            "--dropout: link dropout needs comm='local'",
        ),
        (argv("--method frontier --preset smoke --every 0", gif), "--every"),
        (argv("--method frontier --preset smoke --seed -2", gif), "--seed"),
        (argv("--method frontier --preset smoke --fps 10", html), "--fps"),
        # issue 14: bounded frame sizes and frame rates, refused before any work
        (argv("--method frontier --preset smoke --cell-px 100000", gif), "--cell-px: must be <="),
        (argv("--method frontier --preset paper --cell-px 64", gif), "--cell-px: 64 px per cell"),
        (argv("--method frontier --preset smoke --fps inf", gif), "--fps: must be a finite"),
        (argv("--method frontier --preset smoke --fps nan", gif), "--fps: must be a finite"),
        (argv("--method frontier --preset smoke --fps 1e-300", "--out {out}/r.mp4"), "--fps"),
        (argv("--method frontier --preset smoke --fps 60", gif), "GIF takes 0.1 .. 50"),
        (argv("--method frontier --preset smoke --fps abc", gif), "--fps: expected a number"),
        (argv("--method frontier --preset smoke --every abc", gif), "--every: expected an int"),
        (
            argv("--method frontier --preset large --set max_steps=100000 --every 1", html),
            "--every: keeping 100_001 of 100_000 steps needs",
        ),
        (argv("--method frontier --preset tiny", gif), "preset"),
        (argv("--method frontier --preset smoke --set episodes=3", gif), "training key"),
    ]


def test_cli_bad_input_is_one_line_exit_2_and_writes_nothing(capsys, tmp_path, models) -> None:
    for i, (words, needle) in enumerate(_bad_cases(models)):
        out = tmp_path / f"case{i}"
        out.mkdir()
        args = [a.replace("{out}", str(out)) for a in words]
        code, stdout, err = _run(capsys, "replay", *args)
        assert code == 2, (args, err)
        assert err.startswith("stigmarl: error: ") and err.count("\n") == 1, (args, err)
        assert needle in err, (args, err)
        assert list(out.iterdir()) == [], args  # nothing written


def test_make_spec_errors_are_value_errors(models) -> None:
    model = load_model(models["hybrid"])
    with pytest.raises(ValueError, match="out of range"):
        make_spec("frontier", SMOKE, map_index=30)
    with pytest.raises(ModelError, match="needs a trained model"):
        make_spec("hybrid", SMOKE)
    with pytest.raises(ModelError, match="config hash"):
        make_spec("hybrid", EnvConfig(**{**SMOKE.to_dict(), "max_steps": 61}), model=model)
    assert make_spec("hybrid", SMOKE, model=model, run_seed=3).run_seed == 3


# ---------------------------------------------------------------------- paper size
@pytest.mark.slow
def test_paper_config_replay_size_and_time(capsys, tmp_path) -> None:
    """Writes the paper-config HTML replay and prints its size and time (time not asserted)."""
    rows = []
    for ext in ("html", "gif"):
        out = tmp_path / f"paper.{ext}"
        start = time.perf_counter()
        code, _, err = _run(
            capsys,
            *argv("replay --method frontier --preset paper --map-index 0 --out", out, "--force"),
        )
        wall = time.perf_counter() - start
        assert code == 0, err
        size = out.stat().st_size
        assert size < 20e6
        record = (tmp_path / "paper.npz").stat().st_size
        rows.append(f"paper {ext}: {size / 1e6:.2f} MB, record {record / 1e6:.2f} MB, {wall:.1f} s")
    with capsys.disabled():
        print("\n" + "\n".join(rows))


# ---------------------------------------------------------------------- fault models
FAULTY = SMOKE.replace(false_alarm_rate=0.02, failure_schedule=[[3, 0], [10, 1], [10, 2]])


@pytest.mark.parametrize("method", ["random", "frontier"])
def test_replay_with_faults_is_the_evaluation_run(method) -> None:
    # every drone fails by step 10: the replay runs the world on to the end, as evaluate does
    ev = evaluate(method, FAULTY, maps=2, eval_seed=5, seeds=[1])
    for k in range(2):
        ep = simulate(make_spec(method, FAULTY, map_index=k, eval_seed=5, run_seed=1))
        assert ep.metrics == ev.records[k] and ep.metrics["drones_lost"] == 3
        assert ep.coverage[1:].tobytes() == ev.curves[k].tobytes()
        assert ep.failed_step.tolist() == [3, 10, 10]
        assert ep.failed(2).tolist() == [False] * 3 and ep.failed(10).all()
        assert (ep.positions[10:] == ep.positions[10]).all()  # nobody moves after
        assert ep.alarms.shape[1] == 3 and ep.metrics["false_alarms"] >= len(
            {tuple(a) for a in ep.alarms}
        )


def test_a_video_that_skips_steps_outlines_every_alarm_once(monkeypatch) -> None:
    # frames every 4 steps: each outlines the alarms raised since the frame before it
    import stigmarl.replay.video as video

    ep = simulate(make_spec("random", FAULTY, map_index=0, eval_seed=5, run_seed=1), every=4)
    assert (~np.isin(ep.alarms[:, 0], ep.field_steps)).any()  # alarms between frames
    drawn: list[np.ndarray] = []
    monkeypatch.setattr(video, "render_frame", lambda *a, alarms, **k: drawn.append(alarms))
    for _ in video.replay_frames(ep, cell_px=4):
        pass
    assert len(drawn) == len(ep.field_steps)
    assert np.concatenate(drawn).tolist() == ep.alarms[:, 1:].tolist()
    assert (
        ep.alarms_at(4, since=0).tolist()
        == ep.alarms[(ep.alarms[:, 0] >= 1) & (ep.alarms[:, 0] <= 4), 1:].tolist()
    )


def test_a_failed_drone_is_crossed_out_and_an_alarm_outlined(tmp_path) -> None:
    from stigmarl.render import COLORS, render_rgb

    kinds = np.zeros((4, 6), dtype=np.int8)
    pos = np.array([[1, 1], [2, 4]])
    none = np.zeros(0, dtype=bool)
    img = render_rgb(
        kinds,
        np.zeros((0, 2), np.int64),
        none,
        np.zeros((4, 6), bool),
        pos,
        cell_px=12,
        failed=np.array([True, False]),
        alarms=np.array([[0, 5]]),
    )
    block = img[12:24, 12:24]  # drone 0's cell
    crossed = (block == COLORS["drone_failed"]).all(axis=-1)
    assert crossed[2, 2] and crossed[2, 9] and crossed[9, 2] and not crossed[0, 0]
    assert not (block == COLORS["drone"]).all(axis=-1).any()
    assert (img[24 + 6, 48 + 6] == COLORS["drone"]).all()  # drone 1's disc
    assert (img[0, 60:72] == COLORS["false_alarm"]).all()  # top edge of cell (0, 5)


def test_fault_replay_files_carry_the_failures_and_alarms(tmp_path, capsys) -> None:
    words = ["--method", "random", "--preset", "smoke", "--maps", "2", "--map-index", "1"]
    words += ["--set", "false_alarm_rate=0.02", "--set", "failure_schedule=[[3,0]]"]
    for ext in ("gif", "html"):
        assert main(["replay", *words, "--out", str(tmp_path / ext / f"run.{ext}")]) == 0
    rec = load_record(tmp_path / "gif" / "run.npz")
    assert rec["failed_step"].tolist() == [3, -1, -1] and rec["alarms"].shape[1] == 3
    html_text = (tmp_path / "html" / "run.html").read_text()
    assert '"failed_step"' in html_text and '"alarms"' in html_text
    plain = tmp_path / "plain.html"
    assert main(["replay", *words[:8], "--out", str(plain)]) == 0
    assert '"failed_step"' not in plain.read_text()
    assert "failed_step" not in load_record(tmp_path / "plain.npz")
    # the fault arrays beyond RECORD_KEYS, and the models' streams in the meta (0: eval seed)
    assert set(rec) - set(RECORD_KEYS) - {"meta", "config", "fields_float"} <= set(
        FAULT_RECORD_KEYS
    )
    streams = rec["meta"]["streams"]
    assert streams["false_alarms"] == "stream(0, 'false_alarms', 0, 1)"
    assert set(FAULT_STREAMS) <= set(streams)
    assert not set(FAULT_STREAMS) & set(load_record(tmp_path / "plain.npz")["meta"]["streams"])


def test_where_links_can_fail_the_links_down_are_recorded_and_dotted(tmp_path) -> None:
    from stigmarl.render import COLORS

    cfg = SMOKE.replace(link_model="gilbert_elliott", ge_p_good=0.2)
    ep = simulate(make_spec("stigmergy", cfg, map_index=0, comm="local"))
    assert ep.links_down.shape == ep.links.shape and not (ep.links_down & ep.links).any()
    assert ep.links_down.any() and ep.links.any()
    frames = list(replay_frames(ep, cell_px=8))
    t = int(np.argmax(ep.links_down.any(axis=1)))
    grey = (frames[t] == COLORS["comm_link_down"]).all(axis=-1)
    assert grey.any()
    iid = simulate(make_spec("stigmergy", SMOKE, map_index=0, comm="local", dropout=0.3))
    assert iid.links_down.any() and not (iid.links_down & iid.links).any()  # dropout's too
    t = int(np.argmax(iid.links_down.any(axis=1)))
    assert (list(replay_frames(iid, cell_px=8))[t] == COLORS["comm_link_down"]).all(axis=-1).any()
    for comm, dropout in (("local", 0.0), ("global", 0.0)):  # no link can fail: none recorded
        spec = make_spec("stigmergy", SMOKE, map_index=0, comm=comm, dropout=dropout)
        assert simulate(spec).links_down is None


def test_with_message_delay_the_delayed_links_are_recorded_and_dashed(tmp_path) -> None:
    from stigmarl.render import COLORS

    # delay 0 with jitter 0..1: some links carry this step's map, some an older one
    cfg = SMOKE.replace(comm_delay_jitter=1)
    ep = simulate(make_spec("stigmergy", cfg, map_index=0, comm="local"))
    assert ep.links_delayed.shape == ep.links.shape and not (ep.links_delayed & ~ep.links).any()
    assert ep.links_delayed.any() and (ep.links & ~ep.links_delayed).any()
    frames = list(replay_frames(ep, cell_px=8))
    t = int(np.argmax(ep.links_delayed.any(axis=1)))
    teal = (frames[t] == COLORS["comm_link_delayed"]).all(axis=-1)
    assert teal.any()
    save_record(ep, tmp_path / "d.npz")
    np.testing.assert_array_equal(
        load_record(tmp_path / "d.npz")["links_delayed"], ep.links_delayed
    )
    plain = simulate(make_spec("stigmergy", SMOKE, map_index=0, comm="local"))
    assert plain.links_delayed is None


def test_replay_spec_refuses_a_comm_mode_name():
    """``ReplaySpec`` holds a ``Comm`` (``make_spec`` turns a mode name and a dropout into
    one); a mode name is refused when the record is made, not deep in ``simulate``."""
    with pytest.raises(ValueError, match="comm: expected a Comm"):
        ReplaySpec("random", preset("smoke"), comm="local")


def test_a_record_that_cannot_be_written_takes_the_new_replay_away(tmp_path, capsys, monkeypatch):
    # a full disk while the .npz is written: no file of the pair is left behind, new or
    # forced over an earlier pair (its record would sit beside another run's video)
    import errno

    import stigmarl.replay as rp

    def full(episode, path, **kw):  # noqa: ANN001, ANN003
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    out = tmp_path / "r.html"
    words = ["replay", "--method", "random", "--preset", "smoke", "--out", str(out)]
    assert main([*words, "--map-index", "1"]) == 0  # an earlier pair, --force replaces it
    monkeypatch.setattr(rp, "save_record", full)
    for forced in ([], ["--force"]):
        capsys.readouterr()
        assert main([*words, *forced]) == 2
        err = capsys.readouterr().err
        if not forced:  # (the earlier pair is kept: refused before anything is written)
            assert "exists (use --force" in err
            assert sorted(p.name for p in tmp_path.iterdir()) == ["r.html", "r.npz"]
            continue
        assert err == f"stigmarl: error: {tmp_path / 'r.npz'}: No space left on device\n"
        assert sorted(p.name for p in tmp_path.iterdir()) == []  # neither (nor the lock)
    assert main(words) == 2  # (a new replay: the same)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
