"""EnvConfig: paper defaults, presets, overrides, validation, TOML, map files, JSON and hash."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from stigmarl.cli import main
from stigmarl.config import (
    FAULT_KEYS,
    INT_RANGES,
    MAX_BATTERY_BINS,
    MAX_CONFIG_BYTES,
    MAX_RADIUS,
    MAX_STEPS,
    MEMORY_LIMIT,
    METHOD_OPTIONS,
    OPTIONAL_KEYS,
    PRESETS,
    ConfigError,
    EnvConfig,
    check_fits,
    load_config,
    memory_estimate,
    parse_overrides,
    preset,
    resolve_config,
)
from stigmarl.maploader import MAX_MAP_BYTES
from stigmarl.sim.maps import parse_map_text

# ---------------------------------------------------------------------- defaults and presets
PAPER_VALUES = {
    "height": 40,
    "width": 40,
    "n_drones": 10,
    "n_victims": 20,
    "n_obstacles": 180,
    "n_hazards": 50,
    "exclusion_size": 9,
    "start_size": 7,
    "map_file": None,
    "max_steps": 500,
    "sensing_radius": 2,
    "deposit_coverage": 0.8,
    "deposit_victim": 1.5,
    "deposit_risk": 1.0,
    "evaporation": (0.05, 0.02, 0.03, 0.04),
    "diffusion": (0.08, 0.05, 0.06, 0.07),
    "comm_radius": 6.0,
    "cone_depth": 3,
    "tau_max": 100.0,
    "coverage_bin_edges": (0.01, 0.1, 0.5, 1.5, 4.0),
    "victim_bin_edges": (0.01, 0.1, 0.5, 1.5, 4.0),
    "risk_threshold": 0.1,
    "battery_bins": 4,
    "victim_dir_threshold": 0.05,
    "density_bin_edges": (1, 3),
    "reward_victim": 5.0,
    "reward_new_cells": 1.0,
    "reward_neighbour": 0.3,
    "reward_energy": 0.1,
    "energy_move": 1.0,
    "energy_hover": 0.5,
    "reward_collision": 2.0,
    "reward_hazard": 1.5,
    # §8 method options: SPEC's readings
    "eval_epsilon": 0.0,
    "frontier_knowledge": "shared",
    "random_hover": True,
    # §12 fault and sensing models: all off
    "link_model": "iid",
    "ge_p_bad": 0.05,
    "ge_p_good": 0.25,
    "ge_loss_good": 0.0,
    "ge_loss_bad": 1.0,
    "link_steepness": 10.0,
    "link_midpoint": 0.8,
    "patch_radius": 3,
    "comm_delay": 0,
    "comm_delay_jitter": 0,
    "map_corruption": 0.0,
    "detection_model": "perfect",
    "pod_at_zero": 1.0,
    "pod_range": 2.0,
    "false_alarm_rate": 0.0,
    "failure_rate": 0.0,
    "hazard_failure_prob": 0.0,
    "failure_schedule": (),
}

SMOKE_VALUES = {
    "height": 12,
    "width": 12,
    "n_drones": 3,
    "n_victims": 4,
    "n_obstacles": 10,
    "n_hazards": 4,
    "max_steps": 60,
}


def public_keys(cfg: EnvConfig) -> set[str]:
    return {f.name for f in dataclasses.fields(cfg) if not f.name.startswith("_")}


def test_paper_values_cover_every_key() -> None:
    assert set(PAPER_VALUES) == public_keys(EnvConfig())


@pytest.mark.parametrize(("key", "value"), sorted(PAPER_VALUES.items()))
def test_defaults_are_the_paper_values(key: str, value: object) -> None:
    assert getattr(EnvConfig(), key) == value


def test_paper_preset_is_the_default() -> None:
    assert preset("paper") == EnvConfig()
    assert resolve_config() == EnvConfig()


def test_smoke_preset() -> None:
    cfg = preset("smoke")
    for key, value in SMOKE_VALUES.items():
        assert getattr(cfg, key) == value, key
    # everything else stays at the paper value
    for key in set(PAPER_VALUES) - set(SMOKE_VALUES):
        assert getattr(cfg, key) == PAPER_VALUES[key], key
    assert resolve_config("smoke") == cfg


def test_large_preset_builds() -> None:
    cfg = preset("large")
    assert (cfg.height, cfg.width, cfg.n_drones) == (100, 100, 50)
    assert cfg.n_drones <= cfg.start_size**2


def test_unknown_preset() -> None:
    with pytest.raises(ConfigError, match=r"^preset\b"):
        preset("huge")
    with pytest.raises(ConfigError, match=r"^preset\b"):
        resolve_config("huge")


def test_config_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        EnvConfig().height = 3  # type: ignore[misc]


def test_numbers_are_normalised() -> None:
    cfg = EnvConfig(tau_max=100, evaporation=[0, 0, 0, 0], density_bin_edges=[1, 3])
    assert isinstance(cfg.tau_max, float)
    assert cfg.evaporation == (0.0, 0.0, 0.0, 0.0)
    assert all(isinstance(x, float) for x in cfg.evaporation)
    assert cfg.density_bin_edges == (1, 3)
    assert cfg == EnvConfig(evaporation=(0.0, 0.0, 0.0, 0.0))


# ---------------------------------------------------------------------- overrides
@pytest.mark.parametrize(
    ("item", "key", "value", "typ"),
    [
        ("height=12", "height", 12, int),
        ("height = 12", "height", 12, int),
        ("tau_max=2.5", "tau_max", 2.5, float),
        ("comm_radius=6", "comm_radius", 6, int),
        ("evaporation=[0.1, 0, 0, 0.2]", "evaporation", [0.1, 0, 0, 0.2], list),
        ("map_file=maps/scene one.txt", "map_file", "maps/scene one.txt", str),
        ('map_file="quoted.txt"', "map_file", "quoted.txt", str),
        ("n_drones=true", "n_drones", True, bool),
        ("x=a=b", "x", "a=b", str),
    ],
)
def test_parse_overrides(item: str, key: str, value: object, typ: type) -> None:
    out = parse_overrides([item])
    assert out == {key: value}
    assert type(out[key]) is typ


def test_parse_overrides_later_wins() -> None:
    assert parse_overrides(["height=12", "width=9", "height=13"]) == {"height": 13, "width": 9}


@pytest.mark.parametrize("item", ["height", "=5", " = 5"])
def test_parse_overrides_malformed(item: str) -> None:
    with pytest.raises(ConfigError):
        parse_overrides([item])


def test_an_override_that_is_not_a_string_is_one_config_error() -> None:
    with pytest.raises(ConfigError, match=r"^1: override must be a key=value string$"):
        resolve_config("smoke", overrides=[1])


def test_resolve_overrides_on_a_preset() -> None:
    cfg = resolve_config("smoke", overrides=["max_steps=30", "tau_max=50.5", "comm_radius=4"])
    assert (cfg.height, cfg.max_steps, cfg.tau_max, cfg.comm_radius) == (12, 30, 50.5, 4.0)
    cfg2 = resolve_config(EnvConfig(height=30), overrides={"width": 31})
    assert (cfg2.height, cfg2.width) == (30, 31)


# ---------------------------------------------------------------------- validation
ERROR_CASES = [
    # (keys, key named by the error) -- unknown keys
    pytest.param({"heigth": 40}, "heigth", id="unknown-key"),
    # wrong types
    pytest.param({"height": 4.5}, "height", id="height-float"),
    pytest.param({"height": "40"}, "height", id="height-str"),
    pytest.param({"n_drones": True}, "n_drones", id="n_drones-bool"),
    pytest.param({"tau_max": "big"}, "tau_max", id="tau_max-str"),
    pytest.param({"tau_max": float("nan")}, "tau_max", id="tau_max-nan"),
    pytest.param({"deposit_victim": False}, "deposit_victim", id="deposit-bool"),
    pytest.param({"evaporation": (0.1, 0.1, 0.1)}, "evaporation", id="evaporation-3"),
    pytest.param({"evaporation": "0.1"}, "evaporation", id="evaporation-str"),
    pytest.param({"density_bin_edges": (1.5, 3)}, "density_bin_edges", id="density-float"),
    pytest.param({"map_file": 3}, "map_file", id="map_file-int"),
    # impossible values
    pytest.param({"height": 10, "width": 10}, "n_obstacles", id="too-many-objects"),
    pytest.param({"n_obstacles": 1450}, "n_obstacles", id="one-object-too-many"),
    pytest.param({"height": 8, "n_obstacles": 10}, "exclusion_size", id="zone-larger-than-grid"),
    pytest.param({"exclusion_size": 8}, "exclusion_size", id="zone-even"),
    pytest.param({"start_size": 11}, "start_size", id="start-larger-than-zone"),
    pytest.param({"n_drones": 50}, "n_drones", id="more-drones-than-starts"),
    pytest.param(
        {"evaporation": (0.0, 0.02, 0.03, 0.04), "diffusion": (0.25, 0.05, 0.06, 0.07)},
        "diffusion",
        id="4D-equals-1",
    ),
    pytest.param({"diffusion": (0.08, 0.05, 0.06, 0.3)}, "diffusion", id="4D-above-1"),
    pytest.param({"diffusion": (-0.01, 0.05, 0.06, 0.07)}, "diffusion", id="D-negative"),
    pytest.param({"evaporation": (1.0, 0.02, 0.03, 0.04)}, "evaporation", id="rho-equals-1"),
    pytest.param({"evaporation": (0.05, -0.1, 0.03, 0.04)}, "evaporation", id="rho-negative"),
    # documented in EnvConfig.diffusion: rho + 4 D <= 1, else values can turn negative
    pytest.param(
        {"evaporation": (0.7, 0.02, 0.03, 0.04), "diffusion": (0.2, 0.05, 0.06, 0.07)},
        "diffusion",
        id="rho-plus-4D-above-1",
    ),
    pytest.param({"height": 0}, "height", id="height-zero"),
    pytest.param({"n_victims": -1}, "n_victims", id="victims-negative"),
    pytest.param({"n_hazards": -3}, "n_hazards", id="hazards-negative"),
    pytest.param({"max_steps": 0}, "max_steps", id="max_steps-zero"),
    pytest.param({"sensing_radius": -1}, "sensing_radius", id="radius-negative"),
    pytest.param({"comm_radius": -6.0}, "comm_radius", id="comm-negative"),
    pytest.param({"deposit_coverage": -0.8}, "deposit_coverage", id="deposit-negative"),
    pytest.param({"tau_max": 0.0}, "tau_max", id="tau_max-zero"),
    pytest.param({"coverage_bin_edges": (0.5, 0.1)}, "coverage_bin_edges", id="edges-decreasing"),
    pytest.param({"victim_bin_edges": ()}, "victim_bin_edges", id="edges-empty"),
    pytest.param({"eval_epsilon": 1.5}, "eval_epsilon", id="eval_epsilon-above-1"),
    pytest.param({"eval_epsilon": -0.1}, "eval_epsilon", id="eval_epsilon-negative"),
    pytest.param({"frontier_knowledge": "all"}, "frontier_knowledge", id="knowledge-unknown"),
    pytest.param({"frontier_knowledge": 1}, "frontier_knowledge", id="knowledge-number"),
    pytest.param({"random_hover": 1}, "random_hover", id="hover-number"),
    pytest.param({"random_hover": "yes"}, "random_hover", id="hover-string"),
    pytest.param({"detection_model": "radar"}, "detection_model", id="detection-unknown"),
    pytest.param({"link_model": "mesh"}, "link_model", id="link-model-unknown"),
    pytest.param({"ge_p_bad": 0.1}, "ge_p_bad", id="ge-key-without-its-model"),
    pytest.param({"link_midpoint": 0.5}, "link_midpoint", id="distance-key-without-its-model"),
    pytest.param(
        {"link_model": "distance", "ge_loss_bad": 0.5}, "ge_loss_bad", id="ge-key-with-distance"
    ),
    pytest.param({"link_model": "gilbert_elliott", "ge_p_bad": 1.5}, "ge_p_bad", id="ge-p-above-1"),
    pytest.param(
        {"link_model": "gilbert_elliott", "ge_loss_bad": 1.5}, "ge_loss_bad", id="ge-loss-above-1"
    ),
    pytest.param(
        {"link_model": "gilbert_elliott", "ge_loss_good": -0.1},
        "ge_loss_good",
        id="ge-loss-below-0",
    ),
    pytest.param(
        {"link_model": "gilbert_elliott", "ge_p_bad": 0.0, "ge_p_good": 0.0},
        "ge_p_good",
        id="ge-chain-without-moves",
    ),
    pytest.param(
        {"link_model": "distance", "link_steepness": -1.0}, "link_steepness", id="steep-negative"
    ),
    pytest.param({"comm_delay": -1}, "comm_delay", id="delay-negative"),
    pytest.param({"comm_delay": 1.5}, "comm_delay", id="delay-not-integer"),
    pytest.param({"comm_delay_jitter": -2}, "comm_delay_jitter", id="jitter-negative"),
    pytest.param({"comm_delay": 400, "comm_delay_jitter": 100}, "comm_delay", id="delay-past-end"),
    pytest.param({"map_corruption": 1.2}, "map_corruption", id="corruption-above-1"),
    pytest.param({"map_corruption": -0.1}, "map_corruption", id="corruption-negative"),
    pytest.param({"pod_range": 3.0}, "pod_range", id="pod-key-without-its-model"),
    pytest.param({"pod_at_zero": 0.5}, "pod_at_zero", id="pod0-key-without-its-model"),
    pytest.param(
        {"detection_model": "exponential", "pod_range": 0.0}, "pod_range", id="pod-range-zero"
    ),
    pytest.param(
        {"detection_model": "exponential", "pod_at_zero": 1.5}, "pod_at_zero", id="pod0-above-1"
    ),
    pytest.param({"false_alarm_rate": -0.1}, "false_alarm_rate", id="alarm-negative"),
    pytest.param({"failure_rate": 1.1}, "failure_rate", id="failure-above-1"),
    pytest.param({"hazard_failure_prob": 2}, "hazard_failure_prob", id="hazard-fail-above-1"),
    pytest.param({"hazard_failure_prob": -0.5}, "hazard_failure_prob", id="hazard-fail-below-0"),
    pytest.param({"failure_schedule": [[0, 1]]}, "failure_schedule", id="schedule-step-0"),
    pytest.param({"failure_schedule": [[501, 1]]}, "failure_schedule", id="schedule-past-end"),
    pytest.param({"failure_schedule": [[3, 10]]}, "failure_schedule", id="schedule-no-drone"),
    pytest.param({"failure_schedule": [[3, 1], [9, 1]]}, "failure_schedule", id="schedule-twice"),
    pytest.param({"failure_schedule": [3, 1]}, "failure_schedule", id="schedule-not-pairs"),
    pytest.param({"failure_schedule": [[3, 1.5]]}, "failure_schedule", id="schedule-float"),
]


def assert_names_key(exc: pytest.ExceptionInfo, key: str) -> None:
    msg = str(exc.value)
    assert re.match(rf"{re.escape(key)}\b", msg), f"message should start with {key!r}: {msg!r}"


@pytest.mark.parametrize(("values", "key"), ERROR_CASES)
def test_bad_config_names_the_key(values: dict, key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve_config(overrides=values)
    assert_names_key(exc, key)


def test_bad_key_through_constructor_and_replace() -> None:
    with pytest.raises(ConfigError) as exc:
        EnvConfig(height=4.5)
    assert_names_key(exc, "height")
    with pytest.raises(ConfigError) as exc:
        EnvConfig().replace(colour="red")
    assert_names_key(exc, "colour")
    with pytest.raises(ConfigError) as exc:
        EnvConfig().replace(n_drones=50)
    assert_names_key(exc, "n_drones")


@pytest.mark.parametrize(
    ("item", "key"),
    [("height=abc", "height"), ("n_drones=true", "n_drones"), ("height=12.0", "height")],
)
def test_bad_override_strings(item: str, key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve_config("smoke", overrides=[item])
    assert_names_key(exc, key)


def test_exact_fit_is_accepted() -> None:
    # 12 x 12 grid, 9 x 9 zone: 144 - 81 = 63 cells for objects; 49 start cells for drones
    cfg = EnvConfig(height=12, width=12, n_obstacles=40, n_hazards=13, n_victims=10, n_drones=49)
    assert cfg.n_obstacles + cfg.n_hazards + cfg.n_victims == 63
    with pytest.raises(ConfigError):
        cfg.replace(n_victims=11)


# ---------------------------------------------------------------------- bounds and memory
def test_every_integer_key_has_a_range() -> None:
    ints = {f.name for f in dataclasses.fields(EnvConfig) if f.type == "int"}
    assert set(INT_RANGES) == ints


BIG = 10**400  # an int no float holds
BOUND_CASES = [
    # (override, exact message); the issue's cases first
    pytest.param(
        "max_steps=99999999999999999999",
        "max_steps: must be <= 10,000,000, got 99999999999999999999",
        id="max_steps-huge",
    ),
    pytest.param(
        "max_steps=1000000000000",
        "max_steps: must be <= 10,000,000, got 1000000000000",
        id="max_steps-1e12",
    ),
    pytest.param(
        "battery_bins=1000000000000",
        "battery_bins: must be <= 1,000, got 1000000000000",
        id="battery_bins-1e12",
    ),
    pytest.param("n_drones=4097", "n_drones: must be <= 4,096, got 4097", id="n_drones"),
    pytest.param("height=4000001", "height: must be <= 4,000,000, got 4000001", id="height"),
    pytest.param(
        "width=100001",
        "width: a 40 x 100001 grid exceeds 4,000,000 cells (the memory of one run)",
        id="area-names-the-longer-side",
    ),
    pytest.param(
        "n_victims=10000000", "n_victims: must be <= 4,000,000, got 10000000", id="n_victims"
    ),
    pytest.param(
        "start_size=100000000000000000000",
        "start_size: must be <= 4,000,000, got 100000000000000000000",
        id="start_size",
    ),
    pytest.param("sensing_radius=2001", "sensing_radius: must be <= 2,000, got 2001", id="rs"),
    pytest.param("cone_depth=1000000", "cone_depth: must be <= 2,000, got 1000000", id="cone"),
    pytest.param("cone_depth=0", "cone_depth: must be >= 1, got 0", id="cone-zero"),
    pytest.param("battery_bins=0", "battery_bins: must be >= 1, got 0", id="battery_bins-zero"),
    pytest.param(
        "coverage_bin_edges=[" + ", ".join(str(k) for k in range(1, 102)) + "]",
        "coverage_bin_edges: at most 100 edges, got 101",
        id="edges-count",
    ),
    pytest.param(
        "density_bin_edges=[1, 100000000000000000000]",
        "density_bin_edges: edges are neighbour counts in 0..4096, got [1, 100000000000000000000]",
        id="density-edge",
    ),
    # one table over the state space of 1,000 battery bins and 60 coverage bins
    pytest.param(
        "coverage_bin_edges=[" + ", ".join(str(k) for k in range(1, 60)) + "]",
        "battery_bins: a Q-table of 691,200,000 states needs about 28.3 GB of Q-tables "
        "(limit 8.0 GB)",
        id="q-table-too-large",
    ),
]


@pytest.mark.parametrize(("item", "message"), BOUND_CASES)
def test_values_beyond_their_bound_are_refused(item: str, message: str) -> None:
    overrides = [item, "battery_bins=1000"] if "Q-table" in message else [item]
    with pytest.raises(ConfigError) as exc:
        resolve_config(overrides=overrides)
    assert str(exc.value) == message


TYPE_CASES = [
    # (keys, key named): values of a wrong type that were taken before
    pytest.param({"evaporation": b"\0\0\0\0"}, "evaporation", id="bytes-as-a-list"),
    pytest.param({"diffusion": {0.1, 0.0, 0.01, 0.02}}, "diffusion", id="set-as-a-list"),
    pytest.param({"coverage_bin_edges": {0.5: 1}}, "coverage_bin_edges", id="dict-as-a-list"),
    pytest.param({"tau_max": BIG}, "tau_max", id="int-beyond-float"),
    pytest.param({"victim_bin_edges": [0.5, BIG]}, "victim_bin_edges", id="edge-beyond-float"),
]


@pytest.mark.parametrize(("values", "key"), TYPE_CASES)
def test_values_of_a_wrong_type_are_refused(values: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{key}: expected a list of |^{key}: expected a fin"):
        EnvConfig(**values)


def test_long_values_are_shortened_in_messages() -> None:
    with pytest.raises(ConfigError) as exc:
        EnvConfig(height="x" * 100_000)
    assert str(exc.value).startswith("height: expected an integer, got 'xxx")
    assert len(str(exc.value)) < 100


@pytest.mark.parametrize(
    "keys",
    [
        {"max_steps": MAX_STEPS},
        {"battery_bins": MAX_BATTERY_BINS},
        {"sensing_radius": MAX_RADIUS, "cone_depth": MAX_RADIUS},
        {"height": 2000, "width": 2000, "n_drones": 441, "start_size": 21, "exclusion_size": 21},
    ],
    ids=["max_steps", "battery_bins", "radii", "largest-grid"],
)
def test_values_at_their_bound_are_accepted(keys: dict) -> None:
    assert EnvConfig(**keys).to_dict().items() >= keys.items()


REFUSED_CASES = [
    # (overrides, the exact message)
    pytest.param(
        ["evaporation=[0.1, 0.1, 0.1, 0.1, 0.1]"],
        "evaporation: expected 4 values (coverage, victim, risk, comm), got 5",
        id="quad-of-5",
    ),
    pytest.param(
        ["failure_schedule=[[3, 1, 2]]"],
        "failure_schedule: expected a list of [step, drone] pairs, got [[3, 1, 2]]",
        id="schedule-triple",
    ),
    pytest.param(
        ["failure_schedule=[[3, true]]"],
        "failure_schedule: expected a list of [step, drone] pairs, got [[3, True]]",
        id="schedule-bool-drone",
    ),
    pytest.param(
        ["failure_schedule=[[3, -1]]"],
        "failure_schedule: drone -1 of [3, -1] is not one of the drones 0..9",
        id="schedule-negative-drone",
    ),
    pytest.param(
        ["height=2001", "width=2001"],
        "height: a 2001 x 2001 grid exceeds 4,000,000 cells (the memory of one run)",
        id="square-area-names-height",
    ),
    pytest.param(["deposit_victim=-1.5"], "deposit_victim: must be >= 0, got -1.5", id="dv"),
    pytest.param(["deposit_risk=-1"], "deposit_risk: must be >= 0, got -1.0", id="dr"),
    pytest.param(["energy_move=-1"], "energy_move: must be >= 0, got -1.0", id="energy-move"),
    pytest.param(["energy_hover=-0.5"], "energy_hover: must be >= 0, got -0.5", id="energy-hover"),
    pytest.param(
        ["coverage_bin_edges=[0.1, 0.1]"],
        "coverage_bin_edges: edges must be strictly increasing, got [0.1, 0.1]",
        id="edges-equal",
    ),
    pytest.param(
        ["density_bin_edges=[-1, 3]"],
        "density_bin_edges: edges are neighbour counts in 0..4096, got [-1, 3]",
        id="density-edge-negative",
    ),
    pytest.param(
        ["start_size=6"], "start_size: must be a positive odd number, got 6", id="start-even"
    ),
    pytest.param(["tau_max=inf"], "tau_max: expected a finite number, got inf", id="tau_max-inf"),
    pytest.param(
        ["diffusion=[-inf, 0, 0, 0]"],
        "diffusion: expected a list of finite numbers, got [-inf, 0, 0, 0]",
        id="diffusion-inf",
    ),
]


@pytest.mark.parametrize(("overrides", "message"), REFUSED_CASES)
def test_impossible_values_are_refused_in_one_exact_line(overrides: list, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve_config(overrides=overrides)
    assert str(exc.value) == message


@pytest.mark.parametrize(
    "keys",
    [
        {"comm_radius": 0.0},
        {"evaporation": (0.6, 0.02, 0.03, 0.04), "diffusion": (0.1, 0.05, 0.06, 0.07)},
        {"coverage_bin_edges": tuple(float(k) for k in range(1, 101))},
        {"link_model": "distance", "link_steepness": 0.0},
        {"failure_schedule": ((500, 9),)},
        {"eval_epsilon": 1.0, "false_alarm_rate": 1.0, "failure_rate": 1.0},
        {"hazard_failure_prob": 1.0},
    ],
    ids=[
        "comm_radius-zero",
        "rho-plus-4D-equals-1",
        "100-edges",
        "steepness-zero",
        "last-step-and-drone",
        "rates-of-1",
        "hazard-failure-of-1",
    ],
)
def test_values_on_the_edge_of_their_range_are_accepted(keys: dict) -> None:
    cfg = EnvConfig(**keys)
    assert {k: getattr(cfg, k) for k in keys} == keys


ISSUE_GRID = {"height": 2000, "width": 2000, "n_drones": 441, "start_size": 21}


def test_local_comm_beyond_the_memory_limit_is_refused() -> None:
    cfg = EnvConfig(**ISSUE_GRID, exclusion_size=21)  # global comm fits
    check_fits(cfg)
    with pytest.raises(ConfigError) as exc:
        check_fits(cfg, local=True)
    assert str(exc.value) == (
        "n_drones: local comm on a 2000 x 2000 grid with 441 drones needs about 169.5 GB "
        "of pheromone maps (limit 8.0 GB)"
    )


def test_q_tables_per_drone_beyond_the_limit_name_n_drones() -> None:
    cfg = EnvConfig(height=1000, width=1000, n_drones=49, battery_bins=100)
    check_fits(cfg, q_tables=1)
    with pytest.raises(ConfigError) as exc:
        check_fits(cfg, q_tables=49)
    assert str(exc.value) == (
        "n_drones: 49 Q-tables of 6,912,000 states need about 13.9 GB of Q-tables (limit 8.0 GB)"
    )


def test_a_long_replay_beyond_the_limit_names_max_steps() -> None:
    cfg = EnvConfig(max_steps=MAX_STEPS, n_drones=49)
    check_fits(cfg, local=True, q_tables=49)  # an evaluation fits
    with pytest.raises(ConfigError) as exc:
        check_fits(cfg, local=True, q_tables=49, trace=True)
    assert str(exc.value) == (
        "max_steps: a replay of 10,000,000 steps with 49 drones needs about 11.8 GB of "
        "replay trace (limit 8.0 GB)"
    )


def test_a_sum_beyond_the_limit_is_refused_with_the_total() -> None:
    cfg = preset("smoke")
    parts = memory_estimate(cfg, local=True, q_tables=3)
    limit = max(parts.values())  # the largest part fits exactly, the sum does not
    need = r"3 Q-tables of 276,480 states need about 34\.0 MB of Q-tables, 3[45]\.\d MB in all"
    with pytest.raises(ConfigError, match=rf"^n_drones: {need} \(limit 34\.0 MB\)$"):
        check_fits(cfg, local=True, q_tables=3, limit=limit)
    check_fits(cfg, local=True, q_tables=3, limit=sum(parts.values()))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_fit_local_comm_with_a_table_per_drone(name: str) -> None:
    cfg = preset(name)
    check_fits(cfg, local=True, q_tables=cfg.n_drones)
    assert sum(memory_estimate(cfg, local=True, q_tables=cfg.n_drones).values()) < MEMORY_LIMIT


@pytest.mark.parametrize("local", [False, True])
def test_memory_estimate_counts_what_a_run_allocates(local: bool) -> None:
    from stigmarl.sim.maps import generate_world
    from stigmarl.sim.params import n_states, pack
    from stigmarl.sim.state import new_state

    cfg = preset("smoke")
    world = generate_world(cfg, np.random.default_rng(0))
    st_ = new_state(pack(cfg, comm="local" if local else "global").kernel, world, np.zeros(4))
    parts = memory_estimate(cfg, local=local, q_tables=2)
    assert parts["pheromone maps"] == st_.bufs.nbytes + st_.delta.nbytes + st_.merge_work.nbytes
    assert parts["grid arrays"] == st_.kinds.nbytes + st_.victim_at.nbytes + st_.cover_step.nbytes
    assert parts["coverage curve"] == st_.curve.nbytes
    q = np.zeros((2, n_states(cfg, "hybrid"), 5))
    assert parts["Q-tables"] == q.nbytes + q[..., 0].astype(bool).nbytes
    trace = memory_estimate(cfg, local=local, trace=True)["replay trace"]
    t, n = cfg.max_steps, cfg.n_drones
    assert trace == np.zeros((t + 1, n, 2), np.int64).nbytes + np.zeros((t, n), np.int64).nbytes
    drones = st_.links.nbytes + st_.link_u.nbytes + st_.ints.nbytes + st_.terms.nbytes
    drones += st_.rewards.nbytes + st_.feats.nbytes + st_.state_index.nbytes + st_.pos.nbytes
    drones += st_.lone.nbytes + st_.merge_ids.nbytes
    assert drones <= parts["drone arrays"]


NUMBERS = st.one_of(
    st.integers(),
    st.integers(-(10**30), 10**30),
    st.sampled_from([BIG, -BIG, 2**63, 2**64]),  # beyond int64 and float
    st.floats(),
    st.booleans(),
)
CONFIG_VALUES = st.one_of(
    st.none(),
    NUMBERS,
    st.floats(),
    st.text(max_size=5),
    st.binary(max_size=5),
    st.lists(NUMBERS, max_size=6),
    st.tuples(st.floats(0, 0.3), st.floats(0, 0.3), st.floats(0, 0.3), st.floats(0, 0.3)),
)
KEYS = sorted(PAPER_VALUES)


@given(values=st.dictionaries(st.sampled_from(KEYS), CONFIG_VALUES, max_size=3))
@example(values={"tau_max": BIG})  # was an OverflowError
@example(values={"diffusion": [BIG, 0.0, 0.0, 0.0]})
@settings(max_examples=300)
def test_any_values_give_a_config_or_one_config_error(values: dict) -> None:
    try:
        cfg = EnvConfig(**values)
    except ConfigError as exc:
        key = str(exc).partition(":")[0]
        assert key in PAPER_VALUES, str(exc)
        if len(values) == 1 and "expected" in str(exc):  # a type error names its own key
            assert key in values, str(exc)
    else:
        assert EnvConfig.from_dict(cfg.to_dict()) == cfg
        for key, (low, high) in INT_RANGES.items():
            assert low <= getattr(cfg, key) <= high
        check_fits(cfg, q_tables=1)


# ---------------------------------------------------------------------- TOML
def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


TINY_MAP = "D.V.#\n.~..D\n#....\n"  # 3 x 5, drones (0,0) and (1,4)


def test_toml_with_preset(tmp_path: Path) -> None:
    cfg_file = write(tmp_path / "run.toml", 'preset = "smoke"\nmax_steps = 30\ntau_max = 50\n')
    cfg = resolve_config(config_file=cfg_file)
    assert cfg == preset("smoke").replace(max_steps=30, tau_max=50.0)


def test_toml_then_overrides(tmp_path: Path) -> None:
    cfg_file = write(tmp_path / "run.toml", 'preset = "smoke"\nmax_steps = 30\n')
    cfg = resolve_config("paper", config_file=cfg_file, overrides=["max_steps=40"])
    assert (cfg.height, cfg.max_steps) == (12, 40)


def test_toml_relative_map_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    map_path = write(tmp_path / "conf" / "maps" / "tiny.txt", TINY_MAP)
    cfg_file = write(
        tmp_path / "conf" / "run.toml", 'preset = "smoke"\nmap_file = "maps/tiny.txt"\n'
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the map path must be relative to the TOML file, not cwd
    assert Path(load_config(cfg_file)["map_file"]).resolve() == map_path.resolve()
    cfg = resolve_config(config_file=cfg_file)
    assert Path(cfg.map_file).resolve() == map_path.resolve()
    assert (cfg.height, cfg.width, cfg.n_drones, cfg.max_steps) == (3, 5, 2, 60)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("height = 12.0\n", "height"),
        ("colour = 'red'\n", "colour"),
        ('preset = "bogus"\n', "preset"),
        ("height = = 3\n", "config"),
    ],
)
def test_bad_toml(tmp_path: Path, text: str, key: str) -> None:
    cfg_file = write(tmp_path / "bad.toml", text)
    with pytest.raises(ConfigError) as exc:
        resolve_config(config_file=cfg_file)
    assert_names_key(exc, key)


def test_missing_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        resolve_config(config_file=tmp_path / "nope.toml")
    assert_names_key(exc, "config")


def test_a_toml_file_that_is_not_utf8_is_refused_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe secret = 1\n")
    with pytest.raises(ConfigError) as exc:
        resolve_config(config_file=path)
    assert str(exc.value) == f"config: {path}: not a UTF-8 TOML file"


def test_a_toml_path_that_is_no_regular_file_or_too_large_is_not_read(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(tmp_path)
    assert str(exc.value) == f"config: {tmp_path}: not a regular file"
    big = write(tmp_path / "big.toml", "# padding\n" * (MAX_CONFIG_BYTES // 10 + 1))
    with pytest.raises(ConfigError) as exc:
        load_config(big)
    assert str(exc.value) == f"config: {big}: larger than 1,000,000 bytes"


def test_a_toml_file_of_exactly_the_size_limit_is_read(tmp_path: Path) -> None:
    full = write(tmp_path / "full.toml", "# padding\n" * (MAX_CONFIG_BYTES // 10))
    assert full.stat().st_size == MAX_CONFIG_BYTES
    assert load_config(full) == {}


@pytest.mark.parametrize("text", ['preset = ["smoke"]\n', "preset = {a = 1}\n"])
def test_a_preset_that_is_not_a_name_is_refused(tmp_path: Path, text: str) -> None:
    with pytest.raises(ConfigError, match="^preset: unknown preset"):
        resolve_config(config_file=write(tmp_path / "p.toml", text))


# ---------------------------------------------------------------------- map files
def test_map_file_defines_size_and_counts(tmp_path: Path) -> None:
    path = write(tmp_path / "tiny.txt", TINY_MAP)
    # inherited size / counts are overridden by the file; the 9 x 9 zone does not apply
    cfg = EnvConfig.from_map_file(str(path), height=99, n_drones=7, max_steps=25)
    got = (cfg.height, cfg.width, cfg.n_drones, cfg.n_victims, cfg.n_obstacles, cfg.n_hazards)
    assert got == (3, 5, 2, 1, 2, 1)
    assert cfg.max_steps == 25
    world = cfg.map_world
    np.testing.assert_array_equal(world.starts, [[0, 0], [1, 4]])
    np.testing.assert_array_equal(world.victims, [[0, 2]])
    np.testing.assert_array_equal(world.kinds, parse_map_text(TINY_MAP).kinds)


def test_map_file_through_resolve(tmp_path: Path) -> None:
    path = write(tmp_path / "tiny.txt", TINY_MAP)
    cfg = resolve_config("smoke", overrides=[f"map_file={path}"])
    assert (cfg.height, cfg.width, cfg.n_drones, cfg.max_steps) == (3, 5, 2, 60)


BAD_MAPS = [
    pytest.param(".D.\n.X.\n", ["line 2", "column 2", "'X'"], id="bad-char"),
    pytest.param("D..\n...\n..\n", ["line 3"], id="ragged"),
    pytest.param("D..\n....\n", ["line 2"], id="ragged-long"),
    pytest.param("...\n.V.\n", ["'D'"], id="no-drone"),
    pytest.param("\n\n", ["empty"], id="empty"),
]


@pytest.mark.parametrize(("text", "fragments"), BAD_MAPS)
def test_bad_map_text(text: str, fragments: list[str]) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_map_text(text, source="scene.txt")
    assert_names_key(exc, "map_file")
    for fragment in fragments:
        assert fragment in str(exc.value)


@pytest.mark.parametrize(("text", "fragments"), BAD_MAPS)
def test_bad_map_file(tmp_path: Path, text: str, fragments: list[str]) -> None:
    path = write(tmp_path / "scene.txt", text)
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(str(path))
    assert_names_key(exc, "map_file")
    assert str(path) in str(exc.value)
    for fragment in fragments:
        assert fragment in str(exc.value)


def test_a_ragged_map_is_refused_before_its_grid_is_built(tmp_path: Path, monkeypatch) -> None:
    # a long first line, then a million empty ones: a grid of its first line's width would be
    # 931 GiB (a MemoryError, or a machine's memory overcommitted), not the ragged line's name
    path = write(tmp_path / "wide.txt", "D" + "." * 999_999 + "\n" * 1_000_001 + ".\n")
    grids = []
    monkeypatch.setattr(np, "zeros", lambda *a, **k: grids.append(a) or ())
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(str(path))
    assert str(exc.value) == (
        f"map_file: {path} line 2: 0 columns, expected 1000000 (rows must all be the same length)"
    )
    assert grids == []


def test_a_path_with_a_nul_is_named_as_the_key_it_was_given_for(capsys) -> None:
    assert main(["config", "--set", 'map_file="a\\u0000b"']) == 2
    assert capsys.readouterr().err == (
        "stigmarl: error: map_file: 'a\\x00b': not a file name (a NUL)\n"
    )
    with pytest.raises(ConfigError, match=r"^config: 'a\\x00b': not a file name \(a NUL\)$"):
        load_config("a\0b")


def test_missing_map_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(str(tmp_path / "nope.txt"))
    assert_names_key(exc, "map_file")


SECRET = "hunter2"
NOT_TEXT_MAPS = [
    # (bytes, the problem the message names)
    pytest.param(b"\x89PNG\r\n\x1a\n\xff" + SECRET.encode(), "not UTF-8 text", id="binary"),
    pytest.param(b"D.\n" + SECRET.encode() + b"\xe9\n", "not UTF-8 text", id="latin-1"),
    pytest.param(b"D..\n.\x00" + SECRET.encode() + b"\n", "it has NUL bytes", id="nul"),
]


@pytest.mark.parametrize(("data", "problem"), NOT_TEXT_MAPS)
def test_a_map_file_that_is_not_text_is_refused_without_its_content(
    tmp_path: Path, data: bytes, problem: str
) -> None:
    path = tmp_path / "scene.txt"
    path.write_bytes(data)
    with pytest.raises(ConfigError) as exc:
        resolve_config(overrides={"map_file": str(path)})
    assert str(exc.value) == f"map_file: {path.resolve()}: not a text map file ({problem})"


def test_a_map_path_that_is_a_folder_is_not_read(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(tmp_path)
    assert str(exc.value) == (
        f"map_file: {tmp_path.resolve()}: not a text map file (not a regular file)"
    )


@pytest.mark.parametrize(
    ("char", "named"),
    [("\u00e9", "non-ASCII character"), ("\x07", "control character"), ("\u200b", "non-ASCII")],
)
def test_a_bad_map_character_outside_printable_ascii_is_named_not_echoed(
    char: str, named: str
) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_map_text(f"D.{char}\n", source="scene.txt")
    assert named in str(exc.value) and char not in str(exc.value)
    assert str(exc.value).startswith("map_file: scene.txt line 1 column 3: unexpected ")


def test_a_map_file_beyond_its_size_limit_is_refused_without_reading_it(tmp_path: Path) -> None:
    path = tmp_path / "huge.txt"
    path.write_bytes(b"")
    os.truncate(path, MAX_MAP_BYTES + 1)  # sparse: no disk used
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(path)
    assert str(exc.value) == (
        f"map_file: {path.resolve()}: not a text map file (64,000,001 bytes, at most 64,000,000)"
    )
    os.truncate(path, MAX_MAP_BYTES)  # at the limit it is read (and refused for its content)
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(path)
    assert str(exc.value) == f"map_file: {path.resolve()}: not a text map file (it has NUL bytes)"


def test_a_map_path_under_the_home_folder_is_expanded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    write(tmp_path / "tiny.txt", TINY_MAP)
    monkeypatch.setenv("HOME", str(tmp_path))
    cfg = EnvConfig.from_map_file("~/tiny.txt")
    assert cfg.map_file == str((tmp_path / "tiny.txt").resolve())


def test_the_constructor_checks_the_type_of_map_file_and_takes_a_path(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        EnvConfig(map_file=3)  # type: ignore[arg-type]
    assert str(exc.value) == "map_file: expected a file path, got 3"
    loaded = EnvConfig.from_map_file(write(tmp_path / "tiny.txt", TINY_MAP))
    same = loaded.replace(map_file=Path(loaded.map_file))
    assert same.map_file == loaded.map_file and same.map_world is loaded.map_world


def test_a_map_path_with_a_line_break_gives_a_one_line_message(tmp_path: Path) -> None:
    path = write(tmp_path / "two\nlines.txt", "D.X\n")
    with pytest.raises(ConfigError) as exc:
        EnvConfig.from_map_file(path)
    assert "\n" not in str(exc.value) and "\\n" in str(exc.value)


def test_map_text_tolerates_crlf_and_trailing_blank_lines() -> None:
    world = parse_map_text("D.~  \r\n#V.\r\n\r\n\n")
    np.testing.assert_array_equal(world.kinds, [[0, 0, 2], [1, 0, 0]])


# ---------------------------------------------------------------------- JSON and hash
def from_json(text: str) -> EnvConfig:
    return EnvConfig.from_dict(json.loads(text))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_to_json_round_trips(name: str) -> None:
    cfg = preset(name)
    again = from_json(cfg.to_json())
    assert again == cfg
    assert again.to_json() == cfg.to_json()


def test_to_json_round_trips_with_map_file(tmp_path: Path) -> None:
    cfg = EnvConfig.from_map_file(str(write(tmp_path / "tiny.txt", TINY_MAP)))
    data = json.loads(cfg.to_json())
    assert len(data["map_sha256"]) == 64
    assert from_json(cfg.to_json()) == cfg
    assert EnvConfig.from_dict(cfg.to_dict()) == cfg  # a model manifest's config


@pytest.mark.parametrize("values", [[1, 2], None, "paper"])
def test_from_dict_of_something_not_a_dict_is_a_config_error(values) -> None:
    with pytest.raises(ConfigError, match="^config: expected a dict of keys, got "):
        EnvConfig.from_dict(values)


def test_from_dict_refuses_a_map_file_changed_since_saving(tmp_path: Path) -> None:
    path = write(tmp_path / "tiny.txt", TINY_MAP)
    text = EnvConfig.from_map_file(path).to_json()
    write(path, TINY_MAP.replace("D.V.#", "DV..#"))
    with pytest.raises(ConfigError, match="^map_file: .* has changed since the config was saved"):
        from_json(text)
    with pytest.raises(ConfigError, match="^map_sha256: given without a map_file"):
        EnvConfig.from_dict({"map_sha256": "0" * 64})


def test_config_hash_is_stable() -> None:
    h = EnvConfig().config_hash()
    assert re.fullmatch(r"[0-9a-f]{64}", h)
    assert EnvConfig().config_hash() == h
    assert EnvConfig(height=40, tau_max=100).config_hash() == h  # same values, other spelling
    assert resolve_config("paper").config_hash() == h


CHANGED_VALUES = {
    "height": 41,
    "width": 39,
    "n_drones": 9,
    "n_victims": 19,
    "n_obstacles": 179,
    "n_hazards": 49,
    "exclusion_size": 11,
    "start_size": 5,
    "max_steps": 499,
    "sensing_radius": 3,
    "deposit_coverage": 0.9,
    "deposit_victim": 1.6,
    "deposit_risk": 1.1,
    "evaporation": (0.05, 0.02, 0.03, 0.05),
    "diffusion": (0.08, 0.05, 0.06, 0.08),
    "comm_radius": 5.0,
    "cone_depth": 2,
    "tau_max": 99.0,
    "coverage_bin_edges": (0.01, 0.1, 0.5, 1.5, 5.0),
    "victim_bin_edges": (0.02, 0.1, 0.5, 1.5, 4.0),
    "risk_threshold": 0.2,
    "battery_bins": 5,
    "victim_dir_threshold": 0.06,
    "density_bin_edges": (1, 4),
    "reward_victim": 4.0,
    "reward_new_cells": 2.0,
    "reward_neighbour": 0.4,
    "reward_energy": 0.2,
    "energy_move": 1.1,
    "energy_hover": 0.6,
    "reward_collision": 3.0,
    "reward_hazard": 1.0,
    "patch_radius": 2,
}


def test_changed_values_cover_every_key() -> None:
    # the world's keys; the method options and fault keys are left out of the hash (above)
    leave = {"map_file", *METHOD_OPTIONS, *FAULT_KEYS}
    assert set(CHANGED_VALUES) == public_keys(EnvConfig()) - leave


@pytest.mark.parametrize(("key", "value"), sorted(CHANGED_VALUES.items()))
def test_config_hash_changes_with_each_key(key: str, value: object) -> None:
    assert EnvConfig().replace(**{key: value}).config_hash() != EnvConfig().config_hash()


def test_config_hash_follows_map_content(tmp_path: Path) -> None:
    path = write(tmp_path / "tiny.txt", TINY_MAP)
    h1 = EnvConfig.from_map_file(str(path)).config_hash()
    write(path, TINY_MAP.replace("D.V.#", "DV..#"))  # same size and counts, victim moved
    h2 = EnvConfig.from_map_file(str(path)).config_hash()
    assert h1 != h2


# ---------------------------------------------------------------------- map paths
SCENE = "D..#V\n.~...\n..D..\n"


def test_map_file_hash_does_not_depend_on_the_path_spelling(tmp_path, monkeypatch):
    (tmp_path / "scene.txt").write_text(SCENE)
    monkeypatch.chdir(tmp_path)
    rel = resolve_config("smoke", overrides=["map_file=scene.txt"])
    absolute = resolve_config("smoke", overrides=[f"map_file={tmp_path / 'scene.txt'}"])
    assert rel.config_hash() == absolute.config_hash()
    assert Path(rel.map_file).is_absolute() and rel.map_file == absolute.map_file
    other = tmp_path / "copy"
    other.mkdir()
    (other / "scene.txt").write_text(SCENE)
    moved = resolve_config("smoke", overrides=[f"map_file={other / 'scene.txt'}"])
    assert moved.config_hash() == rel.config_hash()  # same content, another place
    (other / "scene.txt").write_text(SCENE.replace("V", "."))
    changed = resolve_config("smoke", overrides=[f"map_file={other / 'scene.txt'}"])
    assert changed.config_hash() != rel.config_hash()


def test_explicit_keys_that_contradict_the_map_are_refused(tmp_path):
    (tmp_path / "scene.txt").write_text(SCENE)
    path = str(tmp_path / "scene.txt")
    with pytest.raises(ConfigError, match="^n_drones: 7 conflicts with map_file"):
        resolve_config("smoke", overrides=[f"map_file={path}", "n_drones=7"])
    ok = resolve_config("smoke", overrides=[f"map_file={path}", "n_drones=2"])
    assert ok.n_drones == 2 and ok.height == 3  # the preset's 12 x 12 gives way to the map
    (tmp_path / "c.toml").write_text('preset = "smoke"\nn_drones = 4\nmap_file = "scene.txt"\n')
    with pytest.raises(ConfigError, match="^n_drones: 4 conflicts"):
        resolve_config(config_file=tmp_path / "c.toml")


# ---------------------------------------------------------------------- no I/O when building
def _refuse_io(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("EnvConfig opened a file")

    import builtins
    import io
    import os

    for owner, name in [
        (builtins, "open"),
        (io, "open"),
        (os, "open"),
        (Path, "open"),
        (Path, "read_bytes"),
        (Path, "read_text"),
    ]:
        monkeypatch.setattr(owner, name, refuse)


def test_building_a_config_opens_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    loaded = EnvConfig.from_map_file(write(tmp_path / "tiny.txt", TINY_MAP), max_steps=25)
    _refuse_io(monkeypatch)
    EnvConfig()
    EnvConfig(height=20, width=20, n_obstacles=10)
    preset("smoke").replace(max_steps=30)
    moved = loaded.replace(max_steps=40, height=99)  # keeps its map: no file is read again
    assert moved.map_world is loaded.map_world and moved.height == 3
    assert moved.config_hash() != loaded.config_hash()
    assert dataclasses.replace(loaded, tau_max=50.0).map_sha256 == loaded.map_sha256
    assert resolve_config(loaded, overrides=["max_steps=7"]).map_world is loaded.map_world
    # a path alone is not a map: the constructor refuses it rather than reading it
    with pytest.raises(ConfigError, match=r"^map_file: EnvConfig does not read files"):
        EnvConfig(map_file=str(tmp_path / "tiny.txt"))
    with pytest.raises(ConfigError, match=r"^map_file: .* is not the map this config holds"):
        loaded.replace(map_file=str(tmp_path / "other.txt"))


def test_replace_map_file_none_drops_the_map(tmp_path: Path) -> None:
    loaded = EnvConfig.from_map_file(write(tmp_path / "tiny.txt", TINY_MAP))
    plain = loaded.replace(map_file=None, **SMOKE_VALUES)
    assert plain.map_world is None and plain.map_sha256 is None
    assert plain == preset("smoke")
    assert "map_sha256" not in plain.to_json()


def test_from_map_file_checks_its_arguments(tmp_path: Path) -> None:
    path = write(tmp_path / "tiny.txt", TINY_MAP)
    with pytest.raises(ConfigError, match="^colour: unknown key"):
        EnvConfig.from_map_file(path, colour="red")
    with pytest.raises(ConfigError, match="^map_file: "):
        EnvConfig.from_map_file(path, map_file=str(path))
    with pytest.raises(ConfigError, match="^map_file: expected a file path, got 3"):
        EnvConfig.from_map_file(3)  # type: ignore[arg-type]
    cfg = EnvConfig.from_map_file(path)
    assert cfg.map_file == str(path.resolve()) and cfg.map_sha256 is not None


# ---------------------------------------------------------------------- optional keys
# config_hash of each preset before any optional key existed (stigmarl 0.x, phase 1): a config
# of SPEC's model keeps its hash, so models saved then still load
PHASE1_HASHES = {
    "paper": "f6b3eb2ea66c79263b8df5bb34775173e6438e4325511fb519431f0152bad90c",
    "smoke": "32a7d43c53614f9798964bfa06ac95a2e3f1aeaf51a394cfb44e9079c078126a",
    "large": "48547ade95a2646c9612c5ac7428f5965bc42a86f4134ad028ab35909183f974",
}


@pytest.mark.parametrize("name", sorted(PHASE1_HASHES))
def test_optional_keys_at_their_defaults_leave_json_and_hash_as_before(name: str) -> None:
    cfg = preset(name)
    assert cfg.config_hash() == PHASE1_HASHES[name]
    assert not set(cfg.to_dict()) & OPTIONAL_KEYS


def test_a_set_optional_key_is_written_and_read_back() -> None:
    cfg = EnvConfig(eval_epsilon=0.05, frontier_knowledge="own_visited", random_hover=False)
    d = cfg.to_dict()
    assert (d["eval_epsilon"], d["frontier_knowledge"], d["random_hover"]) == (
        0.05,
        "own_visited",
        False,
    )
    assert EnvConfig.from_dict(json.loads(cfg.to_json())) == cfg


def test_fault_keys_are_not_part_of_the_world_hash() -> None:
    # a model trained in SPEC's world is evaluated under any fault model
    cfg = EnvConfig(detection_model="exponential", false_alarm_rate=0.1, failure_schedule=[[2, 0]])
    assert cfg.config_hash() == EnvConfig().config_hash()
    assert set(FAULT_KEYS) <= OPTIONAL_KEYS
    assert EnvConfig.from_dict(json.loads(cfg.to_json())) == cfg
    assert resolve_config(overrides=["failure_schedule=[[5, 2], [9, 0]]"]).failure_schedule == (
        (5, 2),
        (9, 0),
    )


def test_method_options_are_not_part_of_the_world_hash() -> None:
    # a model trained under SPEC's readings is evaluated under any option
    cfg = EnvConfig(eval_epsilon=0.1, frontier_knowledge="own_sensed", random_hover=False)
    assert cfg.config_hash() == EnvConfig().config_hash()
    assert cfg != EnvConfig()
    assert set(METHOD_OPTIONS) <= OPTIONAL_KEYS


@pytest.mark.parametrize(
    ("item", "key", "value"),
    [
        ("random_hover=false", "random_hover", False),
        ("frontier_knowledge=own_sensed", "frontier_knowledge", "own_sensed"),
        ("eval_epsilon=0.05", "eval_epsilon", 0.05),
    ],
)
def test_method_options_from_overrides(item: str, key: str, value: object) -> None:
    assert getattr(resolve_config(overrides=[item]), key) == value


def test_false_alarms_count_their_grid_in_the_memory_estimate() -> None:
    cfg = preset("paper")
    more = memory_estimate(cfg.replace(false_alarm_rate=0.1))["grid arrays"]
    assert more - memory_estimate(cfg)["grid arrays"] == cfg.height * cfg.width * 8


def test_gilbert_elliott_links_count_their_pair_arrays_in_the_memory_estimate() -> None:
    cfg = preset("paper")
    more = memory_estimate(cfg.replace(link_model="gilbert_elliott"))["drone arrays"]
    pairs = cfg.n_drones * (cfg.n_drones - 1) // 2
    assert more - memory_estimate(cfg)["drone arrays"] == pairs * (8 + 1)


@pytest.mark.parametrize(
    ("keys", "kept"),
    [
        ({}, 0),
        ({"comm_delay": 5}, 6),
        ({"comm_delay": 2, "comm_delay_jitter": 3}, 6),
        ({"map_corruption": 0.1}, 1),
    ],
)
def test_sent_maps_count_in_the_memory_estimate(keys, kept) -> None:
    from stigmarl.sim.maps import generate_world
    from stigmarl.sim.params import pack
    from stigmarl.sim.state import new_state

    cfg = preset("smoke").replace(**keys)
    world = generate_world(cfg, np.random.default_rng(0))
    st_ = new_state(pack(cfg, comm="local").kernel, world, np.zeros(4))
    assert st_.sent.shape[0] == kept
    got = memory_estimate(cfg, local=True)["sent maps"]
    arrays = (st_.sent, st_.sent_in, st_.sent_max, st_.ages, st_.corrupt_at, st_.corrupt_values)
    assert got == sum(a.nbytes for a in arrays)
    assert st_.bufs.shape[0] == max(2, kept)  # (the fields of the last `kept` steps)
    maps = memory_estimate(cfg, local=True)["pheromone maps"]
    assert maps == st_.bufs.nbytes + st_.delta.nbytes + st_.merge_work.nbytes
    assert memory_estimate(cfg, local=False)["sent maps"] == 0  # (global comm: none)


def test_large_with_a_delay_of_5_fits_in_1_gb() -> None:
    cfg = preset("large").replace(comm_delay=5)
    assert sum(memory_estimate(cfg, local=True).values()) < 10**9


def test_a_delay_too_long_for_memory_names_comm_delay() -> None:
    from stigmarl.config import check_fits

    cfg = preset("large").replace(comm_delay=600)
    want = r"^comm_delay: keeping 601 steps of messages .* \(limit 8.0 GB\)$"
    with pytest.raises(ConfigError, match=want):
        check_fits(cfg, local=True)
    check_fits(cfg)  # (global comm keeps no messages)
