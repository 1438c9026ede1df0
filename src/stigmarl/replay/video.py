"""GIF and MP4 output: one labelled frame per kept step of an :class:`~stigmarl.replay.Episode`."""

from __future__ import annotations

import itertools
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stigmarl.render import COLORS, colormap, render_frame
from stigmarl.replay.simulate import Episode

__all__ = ["GIF_HEAT_LEVELS", "replay_frames", "write_gif", "write_mp4"]

GIF_HEAT_LEVELS = 32
"""Distinct heat colours in a GIF (one fixed 256-colour palette for every frame)."""


def _default_video_cell_px(grid_shape: tuple[int, int], fmt: str) -> int:
    panel = 200 if fmt == "gif" else 240
    return int(np.clip(panel // max(grid_shape), 1, 12))


def replay_frames(
    ep: Episode,
    cell_px: int,
    heat_levels: int | None = None,
    on_frame: Callable[[int], None] | None = None,
):
    """Yield the labelled frame of every kept step (shared per-layer scale: the episode max)."""
    spec, world = ep.spec, ep.world
    radius = spec.config.sensing_radius
    found = ep.victims_found()
    n_v = len(world.victims)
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
        )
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
    frame. ``fps`` is frames per second (GIF delays are whole centiseconds)."""
    from PIL import Image

    path = Path(path)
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
    ``imageio-ffmpeg``; frames are padded with background to even width and height."""
    import imageio_ffmpeg

    path = Path(path)
    if cell_px is None:
        cell_px = _default_video_cell_px(ep.world.shape, "mp4")
    frames = replay_frames(ep, cell_px, None, on_frame)
    first = next(frames)
    h, w = first.shape[:2]
    ph, pw = h + h % 2, w + w % 2
    bg = np.array(COLORS["background"], dtype=np.uint8)
    canvas = np.empty((ph, pw, 3), dtype=np.uint8)
    canvas[...] = bg
    tmp = _temp_beside(path)
    try:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            (pw, ph),
            fps=fps,
            codec="libx264",
            quality=7,
            macro_block_size=1,
            pix_fmt_out="yuv420p",
            output_params=["-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )
        writer.send(None)
        try:
            for frame in itertools.chain([first], frames):
                canvas[:h, :w] = frame
                writer.send(canvas.tobytes())
        finally:
            writer.close()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
