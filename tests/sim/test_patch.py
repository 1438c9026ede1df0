"""The ``patch`` feature set: each drone's raw window, then battery and density, the same in
the PettingZoo env and the vector env."""

from __future__ import annotations

import numpy as np
import pytest

import stigmarl
from stigmarl.config import preset
from stigmarl.sim.params import FEATURE_NAMES, PATCH_CHANNELS
from tests.helpers import HOVER, E, scene


def window(env, i: int, radius: int) -> np.ndarray:
    """The expected window of drone ``i``, built with numpy from the engine's arrays."""
    eng = env.engine
    side = 2 * radius + 1
    fields = eng.fields[i if eng.comm.local else 0]
    kinds = eng.world.kinds
    h, w = kinds.shape
    out = np.zeros((len(PATCH_CHANNELS), side, side))
    out[4] = 1.0
    r0, c0 = eng.pos[i] - radius
    for dr in range(side):
        for dc in range(side):
            r, c = r0 + dr, c0 + dc
            if 0 <= r < h and 0 <= c < w:
                out[:4, dr, dc] = np.clip(fields[:, r, c], 0.0, env.config.tau_max)
                out[4, dr, dc] = kinds[r, c] == 1  # OBSTACLE
                out[5, dr, dc] = kinds[r, c] == 2  # HAZARD
    return out.astype(np.float32)


@pytest.mark.parametrize("comm", ["global", "local"])
@pytest.mark.parametrize("radius", [0, 2])
def test_the_patch_is_the_window_then_battery_and_density(comm, radius) -> None:
    world, cfg = scene(["D#......", "..~.V...", "...D...."], max_steps=10, patch_radius=radius)
    from stigmarl.sim.maps import HAZARD, OBSTACLE

    assert (OBSTACLE, HAZARD) == (1, 2)
    env = stigmarl.parallel_env(cfg, features="patch", comm=comm)
    env.engine.reset(world, np.random.default_rng(0))
    side = 2 * radius + 1
    size = 6 * side * side
    assert env.observation_space("drone_0").shape == (size + 2,)
    for t in range(4):
        if t:
            env.engine.step([E, HOVER])
        obs = env.engine.obs
        assert obs.shape == (2, size + 2) and obs.dtype == np.float32
        for i in range(2):
            np.testing.assert_array_equal(
                obs[i, :size].reshape(6, side, side), window(env, i, radius)
            )
            feats = env.engine.feature_values[i]
            want = [feats[FEATURE_NAMES.index("b_norm")], feats[FEATURE_NAMES.index("rho_neigh")]]
            np.testing.assert_array_equal(obs[i, size:], np.float32(want))
    # drone 0 at (0, 2) after its moves: the row above is off the grid (obstacle, empty)
    top = obs[0, :size].reshape(6, side, side)[:, 0]
    if radius:
        assert (top[4] == 1).all() and not top[:4].any()
    assert env.observation_space("drone_0").contains(obs[0])


def test_patch_radius_changes_only_the_patch_and_is_refused_out_of_range() -> None:
    from stigmarl.config import ConfigError, EnvConfig

    assert "patch_radius" not in preset("paper").to_dict()  # SPEC's configs: as before
    assert preset("paper").replace(patch_radius=2).config_hash() != preset("paper").config_hash()
    with pytest.raises(ConfigError, match="patch_radius"):
        EnvConfig(patch_radius=-1)
