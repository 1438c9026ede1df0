"""The PPO training loop the deep learners share (IPPO, MAPPO), CleanRL-style (issue 13, item 3).

A learner module (:mod:`stigmarl.deep.ippo`, :mod:`stigmarl.deep.mappo`) gives its network,
a :class:`SharedActor` with its own critic, and calls :func:`train_learner`, which reads top
to bottom as CleanRL's ``ppo.py``: collect a rollout from ``num_envs`` worlds of
:func:`stigmarl.vector_env`, compute GAE advantages per drone, then ``update_epochs`` passes
of clipped-surrogate minibatch updates; the run's folder, log rows, progress and checkpoints
are every learner's :class:`~stigmarl.deep.record.TrainingRun`.

Every drone acts on its own observation (the method's feature set from the vector env,
scaled to ``[0, 1]``) plus a one-hot of its drone id, through one actor shared by all
drones; each drone's transitions are PPO samples of their own, with a value per drone. What
the critic sees is the learner's: the actor's inputs (IPPO), or the global state too
(MAPPO, ``uses_state``: the loop then records :meth:`~stigmarl.vector.VectorEnv.state` at
every step).

A rollout is one whole episode of every world (``max_steps`` steps; CleanRL's ``num_steps``),
so every iteration starts on fresh episodes: iteration ``i`` resets the vector env with a seed
drawn from ``stream(seed, "deep_env", i)``, draws its action uniforms from
``stream(seed, "deep_policy", i)`` and its minibatch order from ``stream(seed,
"deep_minibatch", i)``; the weights start from ``stream(seed, "deep_init")``. A checkpoint
after iteration ``i`` therefore holds all a resumed run needs (weights and Adam state), and
the resumed run ends with the same bits as an uninterrupted one (one torch thread,
:data:`stigmarl.deep.TORCH_THREADS`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.checkpoints import ModelError
from stigmarl.config import MAX_SEED, ConfigError, EnvConfig
from stigmarl.deep import checkpoints as ckpt
from stigmarl.deep import import_torch, machine_fields
from stigmarl.deep.record import TrainingRun, TrainResult
from stigmarl.deep.rollout import sample_actions
from stigmarl.env import STATE_CHANNELS
from stigmarl.methods import Method, get_method
from stigmarl.seeding import stream
from stigmarl.sim.params import pack

torch = import_torch()
nn = torch.nn

__all__ = [
    "LOG_COLUMNS",
    "ROLLOUT_LIMIT",
    "STATE_BUFFER_LIMIT",
    "StateBuffer",
    "check_fits",
    "check_rollout",
    "check_state_buffer",
    "n_features",
    "Config",
    "PatchEncoder",
    "SharedActor",
    "TrainResult",
    "check_field_types",
    "check_ranges",
    "check_run",
    "head",
    "init_generator",
    "layer",
    "manifest_fields",
    "manifest_train_config",
    "policy_mlp",
    "train_learner",
    "value_mlp",
]

LOG_COLUMNS = (
    "iteration",
    "agent_steps",
    "learning_rate",
    "team_return",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
)
"""Columns of ``train_log.csv``, one row per iteration (``team_return``: the mean over the
rollout's worlds of the episode's summed rewards of all drones)."""

STATE_BUFFER_LIMIT = 160 * 10**6
"""Bytes of global states a rollout may hold for a critic on the state (``(max_steps,
num_envs, 11, H, W) float32``), so that a training worker stays under 1 GB: MAPPO on the
paper preset peaked at 830 MB with 4 worlds (141 MB of states) and at 1.11 GB with 7
(246 MB), torch, numba and the env taking about 600 MB. The paper's 40 x 40 grid fits 4."""

ROLLOUT_LIMIT = 400 * 10**6
"""Bytes a rollout's samples may take, as :func:`check_rollout` counts them, so that a
training worker on the paper preset stays under 1 GB: MAPPO on the ``patch`` window peaked
at 950 MB with 2 worlds (375 MB by that count) and at 1.3 GB with 4 (750 MB); IPPO on
``hybrid`` features with its default 16 takes 24 MB. The count leaves out the MLPs'
activations in the update, which grow with the world's drones and steps: IPPO on ``large``
with 13 worlds (395 MB by the count) peaked at 1.35 GB, with 4 at 957 MB."""

PATCH_SAMPLE_BYTES = 35_000
"""Bytes an agent-step of the ``patch`` window adds in the update: its conv nets'
activations and their gradients. Measured: MAPPO on ``patch``, paper grid, 950 MB and
1.3 GB peaks with 2 and 4 worlds, about 175 MB a world of 5,000 agent-steps."""


@dataclass(frozen=True)
class Config:
    """PPO hyper-parameters (IPPO's; MAPPO adds its critic's). Defaults: CleanRL ``ppo.py``
    (Huang et al. 2022), whose values JaxMARL's IPPO and MAPPO configs
    (``baselines/IPPO/config``, ``baselines/MAPPO/config``) share, unless said otherwise."""

    total_steps: int = 2_000_000
    """Agent-steps (drone transitions) to train on, rounded up to whole iterations."""
    num_envs: int = 16
    """Worlds of the vector env per rollout (JaxMARL IPPO: 16; CleanRL: 4)."""
    hidden: int = 64
    """Width of the two hidden tanh layers of the actor and of the critic (CleanRL: 64)."""
    learning_rate: float = 5e-4
    """Adam step size, annealed linearly to 0 (EPyMARL IPPO and MAPPO: 5e-4; CleanRL 2.5e-4
    learns too slowly on the short budgets of the smoke preset)."""
    anneal_lr: bool = True
    """Decay the step size linearly to 0 over the run (CleanRL, JaxMARL)."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per pass."""
    clip_coef: float = 0.2
    """PPO surrogate clipping (and value clipping) range."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (and one at the end)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, PPO_RANGES)

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The config keys (``--set`` routes these to training)."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every key."""
        return dataclasses.asdict(self)


PPO_RANGES: dict[str, tuple[float, float, bool]] = {
    "num_envs": (1, 4096, True),
    "hidden": (1, 4096, True),
    "update_epochs": (1, 1000, True),
    "learning_rate": (0.0, 1.0, False),
    "clip_coef": (0.0, 10.0, False),
    "max_grad_norm": (0.0, 1e6, False),
    "gamma": (0.0, 1.0, True),
    "gae_lambda": (0.0, 1.0, True),
    "ent_coef": (0.0, 1e3, True),
    "vf_coef": (0.0, 1e3, True),
}
"""``key: (low, high, low included)`` of PPO's numeric keys (``high`` always included):
sizes a CPU trains in a day, and coefficients within what float32 updates can carry (a step
size or a coefficient of 1e30 overflows the first update, or fills the weights with NaN)."""


def check_ranges(config: Any, ranges: dict[str, tuple[float, float, bool]]) -> None:
    """One-line :class:`ConfigError` for the first key of ``config`` outside its
    ``ranges[key]`` ``(low, high, low included)``."""
    for key, (low, high, closed) in ranges.items():
        v = getattr(config, key)
        if not ((low <= v if closed else low < v) and v <= high):
            where = f"{'[' if closed else '('}{low:g}, {high:g}]"
            raise ConfigError(f"{key}: must be in {where}, got {v!r}")


def check_field_types(config: Any) -> None:
    """Check a frozen config dataclass's fields by their annotated type, each with a one-line
    :class:`ConfigError`: ``bool`` fields true or false, ``int`` fields integers in ``[1,
    1e12]``, the others finite numbers (stored as ``float``)."""
    for f in fields(config):
        v = getattr(config, f.name)
        if f.type == "bool":
            if not isinstance(v, bool):
                raise ConfigError(f"{f.name}: expected true or false, got {v!r}")
        elif f.type == "int":
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10**12:
                raise ConfigError(f"{f.name}: expected an integer in [1, 1e12], got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{f.name}: expected a finite number, got {v!r}")
        else:
            object.__setattr__(config, f.name, float(v))


def manifest_train_config(config_class: type[Config], manifest: dict[str, Any]) -> Config:
    """The learner's ``config_class`` of a manifest's ``train_config``; a one-line
    :class:`ModelError` when its keys or values do not fit (another learner's, or edited)."""
    try:
        return config_class(**manifest["train_config"])
    except (TypeError, ConfigError) as exc:
        raise ModelError(f"model: its manifest's train_config does not fit: {exc}") from None


# ---------------------------------------------------------------------- network
def init_generator(seed: int) -> torch.Generator:
    """The generator of a network's initial weights: seeded from ``stream(seed, "deep_init")``."""
    rng = stream(seed, "deep_init")
    return torch.Generator().manual_seed(int(rng.integers(0, 2**63 - 1)))


def layer(n_in: int, n_out: int, std: float, gen: torch.Generator) -> nn.Linear:
    """A linear layer with orthogonal weights of gain ``std`` and zero bias (CleanRL)."""
    linear = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(linear.weight, std, generator=gen)
    nn.init.zeros_(linear.bias)
    return linear


def _mlp(n_in: int, hidden: int, n_out: int, out_std: float, gen: torch.Generator) -> nn.Module:
    return nn.Sequential(
        layer(n_in, hidden, math.sqrt(2), gen),
        nn.Tanh(),
        layer(hidden, hidden, math.sqrt(2), gen),
        nn.Tanh(),
        layer(hidden, n_out, out_std, gen),
    )


def policy_mlp(n_in: int, hidden: int, gen: torch.Generator) -> nn.Module:
    """The actor: ``n_in`` -> ``hidden`` -> ``hidden`` -> 5 action logits (tanh; the last
    layer's gain 0.01, CleanRL), initialised from ``gen``."""
    return _mlp(n_in, hidden, ckpt.N_ACTIONS, 0.01, gen)


def value_mlp(n_in: int, hidden: int, gen: torch.Generator) -> nn.Module:
    """A critic head: ``n_in`` -> ``hidden`` -> ``hidden`` -> 1 value (tanh; CleanRL)."""
    return _mlp(n_in, hidden, 1, 1.0, gen)


PATCH_CHANNELS_OUT = (16, 32)
"""Channels of the two 3 x 3 convolutions of :class:`PatchEncoder`."""


class PatchEncoder(nn.Module):
    """The ``patch`` observation's window through a small conv net, the other inputs as they
    are: ``[window (6 k k), rest] -> [z (hidden), rest]``, ``k = 2 r + 1``.

    ``window (6, k, k)`` -> conv 3x3 pad 1 (16) -> ReLU -> conv 3x3 pad 1 (32) -> ReLU ->
    flatten -> linear (hidden) -> ReLU = z: CleanRL's Atari PPO torso (ReLU, orthogonal
    weights of gain sqrt(2)), without its strides, which a 7 x 7 window has no room for.
    ``rest`` is battery, neighbour density and the one-hot drone id.

    Its ReLUs (and those of the conv nets on the global state, :mod:`stigmarl.deep.mappo`,
    :mod:`stigmarl.deep.qmix`) work in place: a convolution's or a linear layer's backward
    reads its input, not its output, so a ReLU can overwrite that output and the update keeps
    one activation a layer instead of two. The same bits (a ReLU's backward reads its result
    either way). MAPPO on ``patch`` (paper preset, 2 worlds, kernels cached): 847,212 against
    913,280 KiB over its first 4 iterations; over its full 2 M agent-steps the peak moves
    from run to run by more than that (two pairs of runs side by side, the same model files:
    880,324 against 988,096 KiB with seed 0, 998,896 against 969,236 with seed 1).

    Attributes:
        n_out: ``hidden + len(rest)``, the width of the encoded inputs.
    """

    def __init__(self, radius: int, n_inputs: int, hidden: int, gen: torch.Generator) -> None:
        super().__init__()
        k = 2 * radius + 1
        self.shape = (6, k, k)
        self.n_window = 6 * k * k
        c1, c2 = PATCH_CHANNELS_OUT
        convs = [nn.Conv2d(6, c1, 3, padding=1), nn.Conv2d(c1, c2, 3, padding=1)]
        for conv in convs:
            nn.init.orthogonal_(conv.weight, math.sqrt(2), generator=gen)
            nn.init.zeros_(conv.bias)
        self.net = nn.Sequential(
            convs[0],
            nn.ReLU(inplace=True),
            convs[1],
            nn.ReLU(inplace=True),
            nn.Flatten(),
            layer(c2 * k * k, hidden, math.sqrt(2), gen),
            nn.ReLU(inplace=True),
        )
        self.n_out = hidden + n_inputs - self.n_window

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.net(x[:, : self.n_window].reshape(-1, *self.shape))
        return torch.cat([z, x[:, self.n_window :]], dim=-1)


def head(
    kind: str, n_inputs: int, hidden: int, gen: torch.Generator, patch_radius: int
) -> nn.Module:
    """The actor (``kind`` ``"policy"``, :func:`policy_mlp`) or a critic (``"value"``,
    :func:`value_mlp`) on ``n_inputs`` actor inputs; for the ``patch`` observation
    (``patch_radius >= 0``) behind a :class:`PatchEncoder` of its own (the encoder's weights
    drawn first), so the MLP sees the conv net's features."""
    mlp = policy_mlp if kind == "policy" else value_mlp
    if patch_radius < 0:
        return mlp(n_inputs, hidden, gen)
    encoder = PatchEncoder(patch_radius, n_inputs, hidden, gen)
    return nn.Sequential(encoder, mlp(encoder.n_out, hidden, gen))


class SharedActor(nn.Module):
    """The base of the learners' networks: the policy every drone shares, on
    ``[obs / obs_high, one_hot(drone id)]`` (:meth:`inputs`).

    A learner's subclass sets ``actor`` (:func:`head` ``"policy"`` on :attr:`n_inputs`) and its
    critic, and defines ``value(x, states, state_rows) -> (M,)``: the values of the rows ``x
    (M, n_inputs)`` (actor inputs), where, when ``uses_state`` is True, row ``m`` is a drone
    of the world whose global state is ``states[state_rows[m]]`` (``states`` a ``(S, 11, H,
    W)`` tensor or a :class:`StateBuffer`; else both are None). Only :meth:`action_probs` is
    used once trained.

    Attributes:
        obs_high: ``(F,) float32`` buffer, the observation space's upper bounds.
        n_drones, n_inputs: ``N`` and ``F + N``.
    """

    uses_state = False

    def __init__(self, obs_high: np.ndarray, n_drones: int) -> None:
        super().__init__()
        self.n_drones = n_drones
        self.n_inputs = len(obs_high) + n_drones
        self.register_buffer("obs_high", torch.as_tensor(obs_high, dtype=torch.float32))

    def inputs(self, obs: torch.Tensor, drone_ids: torch.Tensor) -> torch.Tensor:
        """``(M, F + N)`` actor inputs of ``obs (M, F) float32`` and ``drone_ids (M,)``."""
        one_hot = nn.functional.one_hot(drone_ids, self.n_drones).to(torch.float32)
        return torch.cat([obs / self.obs_high, one_hot], dim=-1)

    def action_probs(self, obs: torch.Tensor, drone_ids: torch.Tensor) -> torch.Tensor:
        """``(M, 5)`` the policy's action probabilities (the deployed policy)."""
        return torch.softmax(self.actor(self.inputs(obs, drone_ids)), dim=-1)


# ---------------------------------------------------------------------- training
def check_run(
    learner: str, method: str, seed: int, train_config: Any, out: Path, resume: bool
) -> Method:
    """The registry row of ``method``, once the run's arguments are checked (one line each):
    ``method`` is trained by ``learner``, ``train_config`` is that learner's ``Config``,
    ``seed`` is an integer in ``0..MAX_SEED``, ``out`` is a folder or absent (present on resume)."""
    row = get_method(method)
    if row.learner != learner:
        raise ConfigError(
            f"method: {method!r} is not trained by {learner} (its learner: {row.learner})"
        )
    module = row.learner_module()
    if type(train_config) is not module.Config:
        raise ConfigError(
            f"train_config: {learner} takes its own Config, got {type(train_config).__name__}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"seed: must be an integer in 0..{MAX_SEED}, got {seed!r}")
    if out.exists() and not out.is_dir():
        raise ModelError(f"--out: {out} exists and is not a folder")
    if resume and not out.is_dir():
        raise ModelError(f"--resume: {out} has no checkpoint (manifest.json) to resume")
    return row


def manifest_fields(
    row: Method, seed: int, config: EnvConfig, n_features: int, train_config: Any
) -> dict[str, Any]:
    """The manifest fields a run fixes (:mod:`stigmarl.deep.checkpoints`): what its network
    is built from (``build_network``) and what a resume must match."""
    return {
        "method": row.name,
        "learner": row.learner,
        "features": row.features,
        "n_drones": config.n_drones,
        "n_features": n_features,
        "n_actions": ckpt.N_ACTIONS,
        "config": config.to_dict(),
        "config_hash": config.config_hash(),
        "seed": seed,
        "train_config": train_config.to_dict(),
        **machine_fields(),
    }


def check_state_buffer(config: EnvConfig, train_config: Config) -> None:
    """One-line :class:`ConfigError` unless the global states of a rollout of ``num_envs``
    worlds, which a critic on the state keeps for its update, fit
    :data:`STATE_BUFFER_LIMIT`, counted as ``float32`` (a :class:`StateBuffer` holds 6 of the
    11 channels in a byte each: the count is the bound, and the defaults it fits stay)."""
    B = train_config.num_envs
    per_world = config.max_steps * len(STATE_CHANNELS) * config.height * config.width * 4
    if per_world > STATE_BUFFER_LIMIT:  # (no number of worlds helps)
        raise ConfigError(
            f"max_steps: a rollout of one world of {config.max_steps} steps holds "
            f"{per_world / 1e6:.0f} MB of global states ({config.height} x {config.width}), "
            f"over the {STATE_BUFFER_LIMIT / 1e6:.0f} MB limit (ppo.STATE_BUFFER_LIMIT): a "
            "critic on the state needs fewer steps or a smaller world"
        )
    if B * per_world > STATE_BUFFER_LIMIT:
        raise ConfigError(
            f"num_envs: a rollout of {B} worlds holds {B * per_world / 1e6:.0f} MB of global "
            f"states, over the {STATE_BUFFER_LIMIT / 1e6:.0f} MB limit "
            f"(ppo.STATE_BUFFER_LIMIT); use num_envs <= {STATE_BUFFER_LIMIT // per_world}"
        )


def n_features(method: str, config: EnvConfig) -> int:
    """Features of one drone's observation of ``method`` on ``config`` (as the vector env
    it trains on has them, without making one)."""
    return pack(config, get_method(method).features).obs_size


def check_rollout(
    config: EnvConfig, train_config: Config, n_features: int, patch: bool = False
) -> None:
    """One-line :class:`ConfigError` unless a rollout's samples fit :data:`ROLLOUT_LIMIT`:
    per agent-step the actor inputs twice (as collected, and the update's copy of the live
    drones' ones, made only once a drone has failed: the count is the bound) and eight
    numbers (action, log-probability, value, reward, done, alive, advantage, return), some
    copied for the update too: ``8 (F + N) + 64`` bytes, and :data:`PATCH_SAMPLE_BYTES`
    more on the ``patch`` window (``patch``)."""
    T, N, B = config.max_steps, config.n_drones, train_config.num_envs
    per_world = T * N * (8 * (n_features + N) + 64 + (PATCH_SAMPLE_BYTES if patch else 0))
    if B * per_world <= ROLLOUT_LIMIT:
        return
    limit = f"over the {ROLLOUT_LIMIT / 1e6:.0f} MB limit (ppo.ROLLOUT_LIMIT)"
    if per_world > ROLLOUT_LIMIT:
        raise ConfigError(
            f"max_steps: a rollout of one world of {T} steps takes {per_world / 1e6:.0f} MB, "
            f"{limit}"
        )
    raise ConfigError(
        f"num_envs: a rollout of {B} worlds takes {B * per_world / 1e6:.0f} MB, {limit}; use "
        f"num_envs <= {ROLLOUT_LIMIT // per_world}"
    )


def check_fits(method: str, config: EnvConfig, train_config: Config) -> None:
    """One-line :class:`ConfigError` unless a PPO run's rollout fits the memory limit
    (:func:`check_rollout`; IPPO's ``check_fits``, MAPPO's checks its states too); what a
    protocol or study checks before it plans any job."""
    patch = get_method(method).features == "patch"
    check_rollout(config, train_config, n_features(method, config), patch)
    world_steps = config.max_steps * train_config.num_envs
    if train_config.num_minibatches > world_steps:
        raise ConfigError(
            f"num_minibatches: a rollout holds {world_steps:,} world-steps (max_steps x "
            f"num_envs), fewer than {train_config.num_minibatches:,} minibatches; use "
            f"num_minibatches <= {world_steps:,}"
        )


def minibatches(
    rng: np.random.Generator, n_samples: int, n_minibatches: int, state_rows: torch.Tensor | None
) -> list[torch.Tensor]:
    """One epoch's minibatches of sample indices, in a random order drawn from ``rng``.

    Without global states (``state_rows`` None: IPPO) the samples are permuted and cut into
    ``n_minibatches`` slices. With them (a critic on the state), the world-steps are
    permuted and cut instead, and a minibatch holds every sample of its world-steps, so the
    critic's conv net runs on a quarter of the states per minibatch rather than on nearly
    all of them (drones of one world-step share a state); JaxMARL's MAPPO minibatches whole
    worlds for the same reason. Measured one after the other on the same host (MAPPO on
    the paper preset, 7 worlds, 105 k agent-steps, one thread): 118 s and a 1.63 GB peak
    with the samples permuted, 32.6 s and 1.11 GB with the world-steps permuted.
    """
    if state_rows is None:
        perm = torch.from_numpy(rng.permutation(n_samples))
        return list(torch.split(perm, -(-n_samples // n_minibatches)))
    steps = torch.unique(state_rows)  # the world-steps with a sample (a drone still flying)
    rank = torch.empty(int(steps[-1]) + 1, dtype=torch.int64)
    rank[steps[torch.from_numpy(rng.permutation(len(steps)))]] = torch.arange(len(steps))
    sample_rank = rank[state_rows]
    order = torch.argsort(sample_rank, stable=True)  # by world-step rank, then sample index
    per_mb = -(-len(steps) // n_minibatches)
    cuts = torch.searchsorted(sample_rank[order], torch.arange(0, len(steps), per_mb)[1:])
    return list(torch.tensor_split(order, cuts))


VALUE_CHUNK_STATES = 256
"""World-steps (of all the rollout's worlds together) whose values :func:`rollout_values`
computes in one call."""


class StateBuffer:
    """A rollout's global states ``(T, B, 11, H, W)``, kept for a critic on the state, with
    the channels that hold small integers (``obstacle`` .. ``drones`` of
    :data:`~stigmarl.env.STATE_CHANNELS`: masks and drone counts) as ``uint8`` and the others
    as ``float32``. Reading states back (``buffer[rows]``) gives exactly the ``float32``
    values written, so the critic sees the same bits as from one ``float32`` buffer, in 20.8
    against 35.2 MB a world of the paper preset (500 steps of 40 x 40). With more than 255
    drones a cell could count more than a byte holds: every channel is then ``float32``.
    """

    def __init__(self, steps: int, worlds: int, shape: tuple[int, ...], n_drones: int) -> None:
        c, h, w = shape
        lo, hi = STATE_CHANNELS.index("obstacle"), STATE_CHANNELS.index("drones") + 1
        self._split = (lo, hi) if n_drones <= 255 and c == len(STATE_CHANNELS) else (c, c)
        lo, hi = self._split
        self.shape = shape
        self._floats = torch.zeros((steps * worlds, c - (hi - lo), h, w))
        self._ints = torch.zeros((steps * worlds, hi - lo, h, w), dtype=torch.uint8)
        self._worlds = worlds

    def put(self, t: int, states: np.ndarray) -> None:
        """Store step ``t``'s states ``(B, 11, H, W) float32`` (world ``b`` at row ``t B + b``)."""
        lo, hi = self._split
        rows = slice(t * self._worlds, (t + 1) * self._worlds)
        s = torch.from_numpy(states)
        self._floats[rows, :lo] = s[:, :lo]
        self._floats[rows, lo:] = s[:, hi:]
        self._ints[rows] = s[:, lo:hi]  # (whole numbers of 0 .. 255: exact)

    def __getitem__(self, rows: torch.Tensor) -> torch.Tensor:
        """``(len(rows), 11, H, W) float32`` the states of the flat rows ``t B + b``."""
        lo, hi = self._split
        out = torch.empty((len(rows), *self.shape))
        out[:, :lo] = self._floats[rows, :lo]
        out[:, lo:hi] = self._ints[rows]
        out[:, hi:] = self._floats[rows, lo:]
        return out


def rollout_values(
    net: SharedActor,
    x_buf: torch.Tensor,
    states: StateBuffer | None,
    worlds: torch.Tensor,
    out: torch.Tensor,
) -> None:
    """``out (T, B*N)``: the critic's values of a rollout's inputs ``x_buf (T, B*N, F + N)``
    (and, for a critic on the state, its global states ``states``, row ``t B + b`` world
    ``b``'s at step ``t``; ``worlds (B*N,)`` the world of each row), computed after the
    rollout in chunks of :data:`VALUE_CHUNK_STATES` world-steps rather than one call per step:
    the weights do not change during a rollout and the actions never read a value, so the
    values are the same ones (up to the last bits of batched kernels).

    Measured against one call per step on the same rollout (MAPPO's critic, paper preset,
    2 worlds x 500 steps, one thread, same process, 6 interleaved rounds, median, busy host):
    162 vs 478 ms a rollout, about 0.3 s of MAPPO's 2.2-3 s iteration.
    """
    T, B = x_buf.shape[0], int(worlds[-1]) + 1
    chunk = max(1, VALUE_CHUNK_STATES // B)
    for t0 in range(0, T, chunk):
        t1 = min(T, t0 + chunk)
        x = x_buf[t0:t1].reshape(-1, x_buf.shape[-1])
        if states is None:
            out[t0:t1] = net.value(x, None, None).reshape(t1 - t0, -1)
        else:
            rows = (torch.arange(t0, t1)[:, None] * B + worlds).reshape(-1)
            out[t0:t1] = net.value(x, states, rows).reshape(t1 - t0, -1)


def train_learner(
    learner: str,
    method: str,
    seed: int,
    config: EnvConfig,
    train_config: Config,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    on_iteration: Callable[[int, int, tuple], None] | None = None,
) -> TrainResult:
    """Train ``method`` (a deep registry row whose learner module is ``learner``) into ``out``.

    Args:
        learner: the learner module's name; its ``Config`` is the type of ``train_config``
            and its ``build_network`` makes the network (as it does when the model is loaded).
        method, seed: the registered deep method and the run's root seed.
        config: env config (global comm, as tabular training, SPEC §10).
        train_config: hyper-parameters (the learner's ``Config``).
        out: output folder (:mod:`stigmarl.deep.checkpoints`), locked for the run.
        resume: continue from the checkpoint in ``out``; force: start over in it.
        on_iteration: called with ``(agent_steps_done, agent_steps_total, log row)`` after
            each iteration (progress bars).
    """
    from stigmarl.vector import vector_env

    tc, out = train_config, Path(out)
    row = check_run(learner, method, seed, tc, out, resume)
    B, N, T = tc.num_envs, config.n_drones, config.max_steps
    row.learner_module().check_fits(method, config, tc)  # (before any world is made)
    envs = vector_env(config, B, row.features, seed=0)
    F = envs.n_features
    fields_ = manifest_fields(row, seed, config, F, tc)
    run = TrainingRun(out, fields_, LOG_COLUMNS, config, tc, on_iteration)
    batch, iterations = run.batch, run.iterations  # agent-steps an iteration: T x B x N
    net = row.learner_module().build_network(fields_)
    state_shape = envs.state_space.shape[1:]  # (11, H, W)
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.learning_rate, eps=1e-5)
    with run:
        start = run.begin(resume, force, net, optimizer)
        ids = torch.arange(N).repeat(B)  # (B*N,) drone id of each row, world-major
        worlds = torch.arange(B).repeat_interleave(N)  # (B*N,) world of each row
        # rollout storage, time-major: (T, B*N, ...); the inputs' one-hot id columns are
        # the same at every step, written once; the global states (T, B, 11, H, W) only
        # for a critic that reads them
        x_buf = torch.zeros((T, B * N, F + N))
        x_buf[:, :, F:] = net.inputs(torch.zeros((B * N, F)), ids)[:, F:]
        state_buf = StateBuffer(T, B, state_shape, N) if net.uses_state else None
        act_buf = torch.zeros((T, B * N), dtype=torch.int64)
        logp_buf = torch.zeros((T, B * N))
        val_buf = torch.zeros((T, B * N))
        rew_buf = torch.zeros((T, B * N))
        done_buf = torch.zeros((T, B * N))
        if start < iterations:  # (a cold cache: the compiler's memory apart)
            envs.compile_apart(state=net.uses_state)
        for it in range(start, iterations):
            lr = tc.learning_rate * (1.0 - it / iterations if tc.anneal_lr else 1.0)
            optimizer.param_groups[0]["lr"] = lr

            # --- rollout: one episode of every world
            env_seed = int(stream(seed, "deep_env", it).integers(0, 2**62))
            obs, _ = envs.reset(seed=env_seed)
            uniforms = torch.from_numpy(stream(seed, "deep_policy", it).random((T, B * N)))
            alive = torch.ones(B * N)  # 0 once a drone has failed (fault models)
            alive_buf = torch.zeros((T, B * N))
            with torch.no_grad():
                for t in range(T):
                    x = x_buf[t]
                    torch.div(torch.from_numpy(obs.reshape(B * N, F)), net.obs_high, out=x[:, :F])
                    logp_all = torch.log_softmax(net.actor(x), -1)
                    action = sample_actions(logp_all.exp(), uniforms[t])
                    act_buf[t] = action
                    logp_buf[t] = logp_all.gather(1, action[:, None])[:, 0]
                    if state_buf is not None:
                        state_buf.put(t, envs.state())
                    alive_buf[t] = alive
                    step = envs.step(action.reshape(B, N).numpy())
                    obs = step.obs
                    rew_buf[t] = torch.from_numpy(step.rewards.reshape(-1)).float()
                    done = np.broadcast_to(step.terminated.reshape(B, -1), (B, N))
                    done_buf[t] = torch.from_numpy(done.reshape(-1).astype(np.float32))
                    alive = alive * (1.0 - done_buf[t])

                rollout_values(net, x_buf, state_buf, worlds, out=val_buf)

                # --- GAE (the last step ends every episode: nothing to bootstrap)
                adv = torch.zeros((T, B * N))
                next_adv = torch.zeros(B * N)
                next_val = torch.zeros(B * N)
                for t in reversed(range(T)):
                    keep = 1.0 - done_buf[t]
                    delta = rew_buf[t] + tc.gamma * next_val * keep - val_buf[t]
                    next_adv = delta + tc.gamma * tc.gae_lambda * keep * next_adv
                    adv[t], next_val = next_adv, val_buf[t]
                returns = adv + val_buf

            # --- update: the samples of drones still flying (all of them: the buffers as
            # they are, not a copy)
            live = alive_buf.reshape(-1) > 0
            live = slice(None) if bool(live.all()) else live
            b_x = x_buf.reshape(-1, F + N)[live]
            b_act, b_logp = act_buf.reshape(-1)[live], logp_buf.reshape(-1)[live]
            b_adv, b_ret = adv.reshape(-1)[live], returns.reshape(-1)[live]
            b_val = val_buf.reshape(-1)[live]
            b_states = state_buf  # each sample's state: row t * B + world of the buffer
            b_state_rows = None
            if state_buf is not None:
                b_state_rows = (torch.arange(T)[:, None] * B + worlds).reshape(-1)[live]
            order_rng = stream(seed, "deep_minibatch", it)
            stats = []
            for _epoch in range(tc.update_epochs):
                for mb in minibatches(order_rng, len(b_x), tc.num_minibatches, b_state_rows):
                    logits = net.actor(b_x[mb])
                    logp_all = torch.log_softmax(logits, -1)
                    new_logp = logp_all.gather(1, b_act[mb][:, None])[:, 0]
                    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
                    log_ratio = new_logp - b_logp[mb]
                    ratio = log_ratio.exp()
                    with torch.no_grad():
                        approx_kl = ((ratio - 1) - log_ratio).mean()
                        clipped = ((ratio - 1.0).abs() > tc.clip_coef).float().mean()
                    mb_adv = b_adv[mb]
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    pg_loss = torch.max(
                        -mb_adv * ratio,
                        -mb_adv * torch.clamp(ratio, 1 - tc.clip_coef, 1 + tc.clip_coef),
                    ).mean()
                    mb_rows = None if b_state_rows is None else b_state_rows[mb]
                    value = net.value(b_x[mb], b_states, mb_rows)
                    v_clipped = b_val[mb] + torch.clamp(
                        value - b_val[mb], -tc.clip_coef, tc.clip_coef
                    )
                    v_loss = (
                        0.5
                        * torch.max((value - b_ret[mb]) ** 2, (v_clipped - b_ret[mb]) ** 2).mean()
                    )
                    loss = pg_loss - tc.ent_coef * entropy + tc.vf_coef * v_loss
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(net.parameters(), tc.max_grad_norm)
                    optimizer.step()
                    stats.append(torch.stack([pg_loss, v_loss, entropy, approx_kl, clipped]))

            # --- log and checkpoint
            done_it = it + 1
            pg, vl, ent, kl, cf = torch.stack(stats).mean(0).tolist()
            team_return = float(rew_buf.reshape(T, B, N).sum(dim=(0, 2)).double().mean())
            run.end_iteration((done_it, done_it * batch, lr, team_return, pg, vl, ent, kl, cf))
    return run.result()
