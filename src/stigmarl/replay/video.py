"""GIF and MP4 output: one labelled frame per kept step of an :class:`~stigmarl.replay.Episode`."""

from __future__ import annotations

import errno
import itertools
import os
import subprocess
import tempfile
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import numpy as np

from stigmarl.render import COLORS, colormap, render_frame
from stigmarl.replay.simulate import Episode

__all__ = [
    "GIF_HEAT_LEVELS",
    "MAX_FRAME_SIDE",
    "MAX_REPLAY_BYTES",
    "FPS_LIMITS",
    "check_fps",
    "check_replay_size",
    "replay_frames",
    "write_gif",
    "write_mp4",
]

GIF_HEAT_LEVELS = 32
"""Distinct heat colours in a GIF (one fixed 256-colour palette for every frame)."""


FPS_LIMITS = {"gif": (0.1, 50.0), "mp4": (0.1, 120.0)}
"""Frames per second a replay takes, by format: a GIF's delays are whole centiseconds and at
least 2 (viewers slow shorter ones down), so it plays at most 50."""

_FFMPEG_ARGS = (
    "-y -f rawvideo -vcodec rawvideo -s {w}x{h} -pix_fmt rgb24 -r {rate} -i - -an "
    "-vcodec libx264 -pix_fmt yuv420p -crf 15 -v error -movflags +faststart"
)
"""The ffmpeg command of :func:`write_mp4` (before the output path): raw RGB frames on stdin."""

MAX_FRAME_SIDE = 8192
"""Largest frame width or height in pixels (H.264's largest level is 8192 x 4320)."""

MAX_REPLAY_BYTES = 4 * 2**30
"""Largest memory a replay may hold: its kept fields (float32) plus, for a GIF, every frame
(one byte a pixel) until the file is written."""


def _default_video_cell_px(grid_shape: tuple[int, int], fmt: str) -> int:
    panel = 200 if fmt == "gif" else 240
    return int(np.clip(panel // max(grid_shape), 1, 12))


def check_fps(fmt: str, fps: float) -> None:
    """Refuse (``ValueError``, ``--fps: ...``) a frame rate outside :data:`FPS_LIMITS`."""
    lo, hi = FPS_LIMITS[fmt]
    if not lo <= fps <= hi:  # also refuses nan and inf
        raise ValueError(
            f"--fps: a {fmt.upper()} takes {lo:g} .. {hi:g} frames per second, got {fps}"
        )


def check_replay_size(
    grid_shape: tuple[int, int], steps: int, fmt: str, every: int, cell_px: int | None
) -> None:
    """Refuse (``ValueError`` naming the flag) a replay whose frames or memory are too large,
    before anything is simulated."""
    from stigmarl.render import frame_layout

    h, w = grid_shape
    kept = -(-steps // every) + 1
    need = kept * 4 * h * w * 4
    if fmt != "html":
        px = cell_px if cell_px is not None else _default_video_cell_px(grid_shape, fmt)
        lay = frame_layout(grid_shape, px, caption=True)
        if max(lay.width, lay.height) > MAX_FRAME_SIDE:
            raise ValueError(
                f"--cell-px: {px} px per cell makes {lay.width} x {lay.height} px frames "
                f"(at most {MAX_FRAME_SIDE} px a side)"
            )
        if fmt == "gif":
            need += kept * lay.width * lay.height
    if need > MAX_REPLAY_BYTES:
        raise ValueError(
            f"--every: keeping {kept:_} of {steps:_} steps needs {need / 2**30:.1f} GiB "
            f"(limit {MAX_REPLAY_BYTES / 2**30:.1f} GiB); use a larger --every"
        )


def replay_frames(
    ep: Episode,
    cell_px: int,
    heat_levels: int | None = None,
    on_frame: Callable[[int], None] | None = None,
):
    """Yield the labelled frame of every kept step (shared per-layer scale: the episode max);
    a frame outlines the false alarms raised since the frame before it."""
    spec, world = ep.spec, ep.world
    radius = spec.config.sensing_radius
    found = ep.victims_found()
    n_v = len(world.victims)
    shown = -1  # the last step drawn: a frame outlines the false alarms raised since then
    for i, t in enumerate(ep.field_steps.tolist()):
        caption = (
            f"{spec.method}  map {spec.map_index}  step {t}/{ep.steps}  "
            f"coverage {ep.coverage[t]:.1f}%  victims {int(found[t])}/{n_v}"
        )
        yield render_frame(
            world.kinds,
            world.victims,
            ep.detected(t),
            ep.covered(t),
            ep.positions[t],
            ep.fields[i],
            cell_px=cell_px,
            sensing_radius=radius,
            comm_links=ep.link_matrix(t),
            scales=ep.field_max,
            caption=caption,
            heat_levels=heat_levels,
            failed=ep.failed(t),
            alarms=ep.alarms_at(t, since=shown),
            down_links=ep.link_down_matrix(t),
            delayed_links=ep.link_delayed_matrix(t),
        )
        shown = t
        if on_frame is not None:
            on_frame(i + 1)


def _temp_beside(path: Path) -> Path:
    """A new empty file next to ``path`` (same suffix, so ffmpeg picks the container), with the
    usual permissions (``mkstemp`` makes 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    try:
        mask = os.umask(0)
        os.umask(mask)
        os.fchmod(fd, 0o666 & ~mask)
    finally:
        os.close(fd)
    return Path(tmp)


def _gif_palette(levels: int) -> np.ndarray:
    """The fixed GIF palette: every :data:`COLORS` entry and the ``levels`` heat colours."""
    heat = colormap(np.arange(levels) / (levels - 1))
    pal = np.concatenate([np.array(list(COLORS.values()), dtype=np.uint8), heat])
    _, first = np.unique(pal, axis=0, return_index=True)
    pal = pal[np.sort(first)]
    if len(pal) > 256:  # pragma: no cover - levels are bounded by the caller
        raise ValueError("GIF palette has more than 256 colours")
    return pal


def write_gif(
    ep: Episode,
    path: str | Path,
    *,
    cell_px: int | None = None,
    fps: float = 10.0,
    on_frame: Callable[[int], None] | None = None,
) -> Path:
    """One frame per kept step, looping; one fixed palette (:data:`GIF_HEAT_LEVELS` heat
    colours), so frames are not re-quantised and the heat colours mean the same in every
    frame. ``fps`` is frames per second (:data:`FPS_LIMITS`: GIF delays are whole
    centiseconds, at least 2)."""
    from PIL import Image

    path = Path(path)
    check_fps("gif", fps)
    if cell_px is None:
        cell_px = _default_video_cell_px(ep.world.shape, "gif")
    pal = _gif_palette(GIF_HEAT_LEVELS)
    pal_img = Image.new("P", (1, 1))
    pal_img.putpalette(pal.ravel().tolist() + [0] * (768 - pal.size))
    images = [
        Image.fromarray(f).quantize(palette=pal_img, dither=Image.Dither.NONE)
        for f in replay_frames(ep, cell_px, GIF_HEAT_LEVELS, on_frame)
    ]
    tmp = _temp_beside(path)
    try:
        duration = max(20, int(round(1000.0 / fps / 10.0)) * 10)
        images[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=duration,
            loop=0,
            optimize=False,
        )
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_mp4(
    ep: Episode,
    path: str | Path,
    *,
    cell_px: int | None = None,
    fps: float = 20.0,
    on_frame: Callable[[int], None] | None = None,
) -> Path:
    """H.264 (``yuv420p``) video, one frame per kept step, through the ffmpeg binary of
    ``imageio-ffmpeg``; frames are padded with background to even width and height.

    ffmpeg's output is captured: a failure is one ``OSError`` naming the file and ffmpeg's
    last line. Why our own pipe: ``imageio_ffmpeg.write_frames`` lets ffmpeg write straight to
    our stderr; the command is the one it builds for these arguments (crf 15 is its
    ``quality=7``), so the files are the same.
    """
    import imageio_ffmpeg

    path = Path(path)
    check_fps("mp4", fps)
    if cell_px is None:
        cell_px = _default_video_cell_px(ep.world.shape, "mp4")
    frames = replay_frames(ep, cell_px, None, on_frame)
    first = next(frames)
    h, w = first.shape[:2]
    ph, pw = h + h % 2, w + w % 2
    bg = np.array(COLORS["background"], dtype=np.uint8)
    canvas = np.empty((ph, pw, 3), dtype=np.uint8)
    canvas[...] = bg
    rate = Fraction(fps).limit_denominator()
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), *_FFMPEG_ARGS.format(w=pw, h=ph, rate=rate).split()]
    tmp = _temp_beside(path)
    try:
        with tempfile.TemporaryFile() as log:
            proc = subprocess.Popen(
                [*cmd, str(tmp)], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log
            )
            try:
                for frame in itertools.chain([first], frames):
                    canvas[:h, :w] = frame
                    proc.stdin.write(canvas.tobytes())
                proc.stdin.close()
            except BrokenPipeError:
                pass  # ffmpeg stopped early: its return code and last line say why
            finally:
                if proc.poll() is None and not proc.stdin.closed:
                    proc.stdin.close()
                code = proc.wait()
            if code != 0:
                log.seek(0)
                lines = log.read().decode("utf-8", "replace").strip().splitlines()
                last = lines[-1].strip() if lines else f"exit code {code}"
                raise OSError(errno.EIO, f"ffmpeg failed: {last}", str(path))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
