"""The names of the per-run metrics (SPEC §10), and the ones a fault model adds.

Plain Python (no compiled code), so the reference engine, the tables and the CSV writers read
the names from here as the compiled episode does.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from stigmarl.config import EnvConfig

__all__ = ["FAULT_METRICS", "METRIC_NAMES", "draws_faults", "failures_on", "metric_names"]

METRIC_NAMES = (
    "coverage_pct",
    "victims_pct",
    "first_victim_step",
    "first_victim_found",
    "steps_to_90_coverage",
    "collisions",
    "hazard_entries",
    "team_return",
)
"""The §10 per-run metrics, in the order of every record and table that lists them."""

FAULT_METRICS = ("false_alarms", "drones_lost", "coverage_at_first_failure")
"""Metrics of the fault models, after :data:`METRIC_NAMES` in every record of a config that
switches their model on (:func:`metric_names`): ``false_alarms`` (false detections raised),
``drones_lost`` (drones failed by the end) and ``coverage_at_first_failure`` (``coverage_pct``
after the step of the first failure; None, an empty CSV cell, when no drone failed)."""


def failures_on(config: EnvConfig) -> bool:
    """Whether a drone can fail in ``config`` (a failure rate, a hazard failure probability
    or a schedule)."""
    return (
        config.failure_rate > 0 or config.hazard_failure_prob > 0 or bool(config.failure_schedule)
    )


def draws_faults(config: EnvConfig) -> bool:
    """Whether a run of ``config`` draws from the fault streams (exponential detection, false
    alarms, failures, delay jitter, map corruption; the link models draw from the comm
    stream)."""
    return (
        config.detection_model != "perfect"
        or config.false_alarm_rate > 0
        or failures_on(config)
        or config.comm_delay_jitter > 0
        or config.map_corruption > 0
    )


def metric_names(config: EnvConfig) -> tuple[str, ...]:
    """The metrics of a run of ``config``: :data:`METRIC_NAMES`, then ``false_alarms`` when
    ``false_alarm_rate > 0`` and the two failure metrics when drones can fail, so a config
    of SPEC's world has SPEC's records."""
    extra = ("false_alarms",) if config.false_alarm_rate > 0 else ()
    if failures_on(config):
        extra += ("drones_lost", "coverage_at_first_failure")
    return METRIC_NAMES + extra
