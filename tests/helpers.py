"""Shared test helpers: hand-built scenes, the engines under test and the SPEC constants.

Import them as ``from tests.helpers import ...`` (``tests`` is a package; ``tests/conftest.py``
holds only the hypothesis profile and the fixtures).

The hand-built scene tests (``tests/sim/test_step.py``, ``test_features.py``, ``test_fields.py``,
``test_episode.py``) have exact expected values worked out by hand from SPEC with the paper's
parameters: ``r_s = 2`` (5 x 5 window), deposits 0.8 / 1.5 / 1.0,
``rho = (0.05, 0.02, 0.03, 0.04)``, ``D = (0.08, 0.05, 0.06, 0.07)``, cones of 1 + 3 + 5 cells,
``r_c = 6``, ``tau_max = 100``. After ``reset`` the fields are exactly the deposits (Eq. 1 on
all-zero fields).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from stigmarl.config import EnvConfig
from stigmarl.sim.engine import Engine
from stigmarl.sim.maps import HAZARD, OBSTACLE, World, parse_map_text
from stigmarl.sim.reference import ReferenceEngine

KILLABLE = ["nice", "-n", "10"] if shutil.which("nice") else []
"""Prefix of a command a test kills mid-run (``[*KILLABLE, EXE, ...]``): at a lower priority
the victim yields to the test that polls it on a busy host, so the kill still lands mid-run
(``nice`` execs the command: the same pid). Not the lowest: a victim at 19 beside a busy
process gets so little of a core that the test's wait for it could run out."""


def kill_mid_run(
    cmd: Sequence[str],
    progress: Callable[[], int],
    at_least: int,
    *,
    group: bool = False,
    timeout: float = 300.0,
) -> int:
    """Start ``cmd`` (at :data:`KILLABLE`'s priority, its output dropped), SIGKILL it once
    ``progress()`` reaches ``at_least`` (read every 10 ms, for at most ``timeout`` s) and
    return ``progress()`` after the kill: the kill-and-resume tests' victim. ``group``: the
    command in a session of its own, killed with its workers (a machine that goes down)."""
    proc = subprocess.Popen(
        [*KILLABLE, *cmd],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=group,
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and progress() < at_least and proc.poll() is None:
        time.sleep(0.01)
    assert proc.poll() is None, f"{cmd[0]} exited ({proc.returncode}) before its kill: {cmd}"
    if group:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    else:
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait() == -signal.SIGKILL
    return progress()


def checkpointed(manifest: Path, key: str) -> Callable[[], int]:
    """A :func:`kill_mid_run` progress: the checkpoint count ``key`` (``iterations_done``,
    ``episodes_done``) of the ``manifest.json`` at ``manifest``, 0 before there is one."""

    def read() -> int:
        try:
            return int(json.loads(manifest.read_text())[key])
        except (OSError, ValueError):
            return 0

    return read


def finished_jobs(out: Path) -> Callable[[], int]:
    """A :func:`kill_mid_run` progress: the jobs of the run in ``out`` with a ``done.json``."""
    return lambda: len(list(out.glob("jobs/*/done.json")))


ENGINES = (Engine, ReferenceEngine)
"""Both engine classes: every hand-built scene runs through the compiled one and the oracle."""

N, S, W, E, HOVER = 0, 1, 2, 3, 4
"""Actions (SPEC §2)."""

COVERAGE, VICTIM, RISK, COMM = 0, 1, 2, 3
"""Pheromone layers (SPEC §4)."""


def world_from_rows(rows: Sequence[str]) -> World:
    """A :class:`World` from text rows (``.`` free, ``#`` obstacle, ``~`` hazard, ``V``, ``D``)."""
    return parse_map_text("\n".join(rows) + "\n")


def config_for(world: World, max_steps: int = 20, **overrides: object) -> EnvConfig:
    """A generation-valid config whose size and counts match ``world``.

    The start square is the smallest odd square holding the drones and the exclusion zone is
    the same size, so the generation-fit checks (§1) pass for small hand-built scenes.
    """
    h, w = world.shape
    n = int(world.starts.shape[0])
    side = math.isqrt(n - 1) + 1  # smallest side with side**2 >= n
    side += 1 - side % 2  # odd
    values: dict[str, object] = {
        "height": h,
        "width": w,
        "n_drones": n,
        "n_victims": int(world.victims.shape[0]),
        "n_obstacles": int((world.kinds == OBSTACLE).sum()),
        "n_hazards": int((world.kinds == HAZARD).sum()),
        "exclusion_size": side,
        "start_size": side,
        "max_steps": max_steps,
    }
    values.update(overrides)
    return EnvConfig(**values)


def scene(rows: Sequence[str], max_steps: int = 20, **overrides: object) -> tuple[World, EnvConfig]:
    """The world of ``rows`` and a config matching it."""
    world = world_from_rows(rows)
    return world, config_for(world, max_steps=max_steps, **overrides)


def empty_rows(
    height: int,
    width: int,
    drones: Sequence[tuple[int, int]] = (),
    victims: Sequence[tuple[int, int]] = (),
    obstacles: Sequence[tuple[int, int]] = (),
    hazards: Sequence[tuple[int, int]] = (),
) -> list[str]:
    """Text rows of a free ``height x width`` grid with the given cells marked."""
    grid = [["."] * width for _ in range(height)]
    for cells, ch in ((obstacles, "#"), (hazards, "~"), (victims, "V"), (drones, "D")):
        for r, c in cells:
            grid[r][c] = ch
    return ["".join(row) for row in grid]


def started(
    engine_cls: type,
    world: World,
    config: EnvConfig,
    comm: str = "global",
    dropout: float = 0.0,
    features: str = "hybrid",
    comm_seed: int = 0,
):
    """An engine of ``engine_cls`` reset on ``world``."""
    engine = engine_cls(config, features=features, comm=comm, dropout=dropout)
    engine.reset(world, np.random.default_rng(comm_seed))
    return engine


def window_mask(shape: tuple[int, int], r: int, c: int, radius: int = 2) -> np.ndarray:
    """``(H, W) bool``: the in-grid cells within Chebyshev ``radius`` of ``(r, c)``."""
    mask = np.zeros(shape, dtype=bool)
    mask[max(0, r - radius) : r + radius + 1, max(0, c - radius) : c + radius + 1] = True
    return mask


# ====================================================================== hand-built scenes
CONE = 3.2 / 9  # a full 9-cell cone whose first two rings (4 cells) hold 0.8 each


STEPS = {N: (-1, 0), S: (1, 0), W: (0, -1), E: (0, 1), HOVER: (0, 0)}


# Table 3 radices in order: tau_c, tau_v, risk, battery, obstacles, victim_dir, coverage_dir,
# density.
RADICES = (6, 6, 2, 4, 16, 5, 4, 3)


FACTORS = (
    "tau_c",
    "tau_v",
    "risk",
    "battery",
    "obstacles",
    "victim_dir",
    "coverage_dir",
    "density",
)


NONE = 4  # victim direction "none"


def mixed_radix(values: dict[str, int], names: tuple[str, ...] = FACTORS) -> int:
    """State index of the factor ``values`` over ``names`` (first most significant)."""
    index = 0
    for name in names:
        index = index * RADICES[FACTORS.index(name)] + values[name]
    return index


def decode(index: int) -> dict[str, int]:
    """Hybrid state index back to its eight Table 3 factors."""
    out = {}
    for name, radix in zip(reversed(FACTORS), reversed(RADICES), strict=True):
        index, out[name] = divmod(index, radix)
    assert index == 0
    return out


def terms(victim=0.0, cells=0.0, neigh=0.0, energy=0.0, coll=0.0, haz=0.0) -> list[float]:
    """Expected ``reward_terms`` row: signed contributions in SPEC §7 order."""
    return [victim, cells, neigh, energy, coll, haz]


MOVE, HOVER_COST = -0.1, -0.05  # energy terms: 0.1 * 1.0 and 0.1 * 0.5


def assert_terms(engine, expected_rows) -> None:
    expected = np.array(expected_rows, dtype=float)
    np.testing.assert_allclose(engine.reward_terms, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(engine.rewards, expected.sum(axis=1), rtol=1e-12, atol=1e-12)


def center_scene(**marks):
    """9 x 9 free grid, one drone at (4, 4), other cells as given."""
    return scene(empty_rows(9, 9, drones=[(4, 4)], **marks))


LINE = empty_rows(3, 13, drones=[(0, 0), (0, 6), (0, 12)])  # 0-1 and 1-2 at 6.0, 0-2 at 12.0


LINE_LINKS = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=bool)


def own_map(drone: tuple[int, int], comm: float) -> np.ndarray:
    """``(4, 3, 13)`` the reset deposits of one drone of the ``LINE`` scene."""
    out = np.zeros((4, 3, 13))
    out[COVERAGE] = 0.8 * window_mask((3, 13), *drone)
    out[COMM][drone] = comm
    return out


def argv(*parts: object) -> list[str]:
    """A command line: every ``str`` part split at whitespace, any other part (a path) one word.

    ``argv("replay --method frontier --out", tmp_path / "r.gif")`` is
    ``["replay", "--method", "frontier", "--out", str(tmp_path / "r.gif")]``.
    """
    return [w for p in parts for w in (p.split() if isinstance(p, str) else [str(p)])]


def wait_until_unlocked(folder: Path, timeout: float = 60.0) -> None:
    """Wait until no process holds ``folder``'s lock: a killed run's forked workers share its
    ``flock`` (a fork shares the open file) until they are gone, a moment after the run.
    Fails the test if it is still held after ``timeout`` seconds."""
    from stigmarl.io import LOCK_NAME

    lock = Path(folder) / LOCK_NAME
    deadline = time.monotonic() + timeout
    while _locked(lock):
        assert time.monotonic() < deadline, f"{folder} is still locked after {timeout} s"
        time.sleep(0.05)


def _locked(lock: Path) -> bool:
    """Whether a process holds the ``flock`` on the file ``lock`` (False when it is gone)."""
    try:
        fh = lock.open("rb")
    except FileNotFoundError:
        return False
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False
