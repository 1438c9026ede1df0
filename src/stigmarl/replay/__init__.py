"""Replays: re-simulate one evaluation run exactly and write it as a GIF, an MP4 or an HTML viewer.

A replay names an evaluation run of :func:`stigmarl.evaluation.evaluate` by (config, method,
model, evaluation seed, run seed, map index, comm) and re-simulates it step by step
through :class:`~stigmarl.env.StigmergyEnv` and :func:`~stigmarl.policies.make_policy`, with the
streams evaluation uses: map ``eval_world(config, eval_seed, k)``, policy ``stream(eval_seed,
"policy", s, k)``, comm ``stream(eval_seed, "comm", s, k)``, where ``s`` is the model's training
seed for a learned method and the policy seed for a rule-based one. The Python policies make the
same draws as the compiled loop, so the replay *is* that run: its final metrics equal the run's
row of ``episodes.csv``.

Every step records positions, actions, rewards, detections, coverage and the comm links; the
pheromone fields (the shared map, or in local comm the element-wise maximum of the drones'
maps, as the renderer shows) are kept every ``every`` steps and at the last step. From this
:class:`Episode`:

- :func:`write_gif` and :func:`write_mp4` draw one labelled :func:`~stigmarl.render.render_frame`
  per kept step, each layer on the episode's own colour scale (its maximum over all steps);
- :func:`write_html` writes one self-contained page (inline JS, CSS and data; no network): a
  canvas viewer with play / pause / step / scrub, a layer choice, sensing-window and link
  toggles and a live readout, the data as zlib-compressed base64 typed arrays (fields quantised
  to uint8 on the per-layer scale) decoded by the browser's ``DecompressionStream``;
- :func:`save_record` writes the compact ``.npz`` record (:data:`RECORD_KEYS`).
"""

# html_data, html_text, quantise_fields and GIF_MAX_FRAMES are public but were
# never in __all__; the redundant aliases keep them importable from here as before
from stigmarl.replay.html import ACTION_NAMES, write_html
from stigmarl.replay.html import html_data as html_data
from stigmarl.replay.html import html_text as html_text
from stigmarl.replay.record import (
    FAULT_RECORD_KEYS,
    RECORD_KEYS,
    load_record,
    record_path,
    save_record,
)
from stigmarl.replay.record import quantise_fields as quantise_fields
from stigmarl.replay.simulate import (
    FORMATS,
    HTML_FIELD_BUDGET,
    Episode,
    ReplaySpec,
    auto_every,
    make_spec,
    simulate,
)
from stigmarl.replay.simulate import GIF_MAX_FRAMES as GIF_MAX_FRAMES
from stigmarl.replay.video import (
    FPS_LIMITS,
    GIF_HEAT_LEVELS,
    check_fps,
    check_replay_size,
    replay_frames,
    write_gif,
    write_mp4,
)

__all__ = [
    "ACTION_NAMES",
    "FORMATS",
    "FPS_LIMITS",
    "GIF_HEAT_LEVELS",
    "HTML_FIELD_BUDGET",
    "FAULT_RECORD_KEYS",
    "RECORD_KEYS",
    "Episode",
    "ReplaySpec",
    "auto_every",
    "check_fps",
    "check_replay_size",
    "load_record",
    "make_spec",
    "record_path",
    "replay_frames",
    "save_record",
    "simulate",
    "write_gif",
    "write_html",
    "write_mp4",
]
