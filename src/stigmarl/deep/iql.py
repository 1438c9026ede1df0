"""IQL: independent Q-learning with one double DQN shared by every drone (issue 13, item 3).

Each drone acts on its own observation (the method's feature set from the vector env, scaled
to ``[0, 1]``) plus a one-hot of its drone id, through one Q-network shared by all drones
(Tan 1993's independent learners with parameter sharing, as EPyMARL's and JaxMARL's IQL);
every drone's transitions are DQN samples of their own. The module reads top to bottom as
CleanRL's ``dqn.py``:

- an MLP ``[obs / obs_high, one_hot(drone id)]`` -> 64 -> 64 -> 5 action values (ReLU);
- a replay buffer of per-drone transitions (numpy arrays of fixed capacity, a ring);
- epsilon-greedy actions, epsilon decaying linearly over a fraction of the run;
- a target network, copied from the online one every ``target_network_frequency`` steps
  (or moved towards it by Polyak averaging, ``tau < 1``);
- double-Q targets (van Hasselt et al. 2016): the online network picks the next action, the
  target network values it; the Huber loss (Mnih et al. 2015's error clipping; Stable-
  Baselines3's DQN), the gradient norm clipped.

The vector env (:func:`stigmarl.vector_env`) runs ``num_envs`` worlds; an iteration is one
whole episode of every world (``max_steps`` vector steps), so every iteration starts on fresh
episodes, as the PPO loop's (:mod:`stigmarl.deep.ppo`). At every vector step each drone still
flying adds its transition to the buffer, and (once ``learning_starts`` agent-steps are done)
every ``train_frequency`` vector steps one minibatch of ``batch_size`` transitions, drawn
uniformly with replacement, makes one Adam step. The last step of an episode is terminal, as
the env reports it (the observation has no clock), and so is a drone's failure.

Streams: iteration ``i`` resets the vector env with a seed drawn from ``stream(seed,
"deep_env", i)``, draws its exploration uniforms and random actions from ``stream(seed,
"deep_policy", i)`` and its minibatch indices from ``stream(seed, "deep_minibatch", i)``; the
weights start from ``stream(seed, "deep_init")`` (the target network starts as their copy).
Epsilon and the update and target schedules are functions of the vector steps done, which
the iteration fixes. Exact resume: a checkpoint after iteration ``i`` holds the online
weights, the Adam state, and as training state (``train.*`` tensors of the safetensors file,
:func:`stigmarl.deep.checkpoints.save_checkpoint`) the target network's weights and the whole
replay buffer (its arrays and the count of transitions ever added, which gives its write
position and fill), so a resumed run ends with the same bits as an uninterrupted one (one
torch thread, :data:`stigmarl.deep.TORCH_THREADS`). The buffer makes checkpoints large
(``buffer_size`` x 168 bytes at 18 features: 17 MB by default).

Once trained the policy is greedy: :meth:`QNetwork.action_probs` is the one-hot of the
arg-max action (ties go to the lowest action index, as ``torch.argmax``), which
:func:`stigmarl.deep.rollout.sample_actions` turns into that action whatever its uniform, so
evaluation is deterministic given the maps and its rows stay paired with other methods'.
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
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.deep import checkpoints as ckpt
from stigmarl.deep import import_torch
from stigmarl.deep.ppo import (
    SharedActor,
    TrainResult,
    check_field_types,
    check_ranges,
    check_run,
    init_generator,
    layer,
    manifest_fields,
    manifest_train_config,
    n_features,
)
from stigmarl.deep.record import TrainingRun
from stigmarl.seeding import stream

torch = import_torch()
nn = torch.nn

__all__ = [
    "LOG_COLUMNS",
    "REPLAY_LIMIT",
    "Config",
    "QNetwork",
    "ReplayBuffer",
    "TrainResult",
    "build_network",
    "check_fits",
    "check_replay",
    "epsilon",
    "n_features",
    "train",
    "update_target",
]

LOG_COLUMNS = ("iteration", "agent_steps", "epsilon", "team_return", "td_loss", "q_mean")
"""Columns of ``train_log.csv``, one row per iteration: ``epsilon`` at the iteration's last
step, ``team_return`` the mean over its worlds of the episode's summed rewards of all drones,
``td_loss`` and ``q_mean`` the means over its updates of the loss and of ``Q(s, a)`` (``nan``
before the first update)."""

REPLAY_LIMIT = 128 * 10**6
"""Bytes the replay buffer may hold: a checkpoint copies it once more while it is written, and
with the ~600 MB that torch, numba and the env take a training worker stays under 1 GB."""


IQL_RANGES: dict[str, tuple[float, float, bool]] = {
    "num_envs": (1, 4096, True),
    "hidden": (1, 4096, True),
    "batch_size": (1, 4096, True),
    "learning_rate": (0.0, 1.0, False),
    "max_grad_norm": (0.0, 1e6, False),
    "gamma": (0.0, 1.0, True),
    "start_e": (0.0, 1.0, True),
    "end_e": (0.0, 1.0, True),
    "tau": (0.0, 1.0, False),
    "exploration_fraction": (0.0, 1.0, False),
}
"""``key: (low, high, low included)`` of the Q-learners' numeric keys (QMIX's and VDN's
too), as :data:`stigmarl.deep.ppo.PPO_RANGES` (a minibatch of QMIX's 4,096 joint transitions
on ``large`` holds 3.6 GB of states)."""


@dataclass(frozen=True)
class Config:
    """IQL hyper-parameters. Defaults: CleanRL ``dqn.py`` (Huang et al. 2022) unless said
    otherwise, its counts of single-env steps turned into this loop's units (a vector step
    adds ``num_envs x n_drones`` transitions: 48 on smoke)."""

    total_steps: int = 2_000_000
    """Agent-steps (drone transitions) to train on, rounded up to whole iterations."""
    num_envs: int = 16
    """Worlds of the vector env (as IPPO's, JaxMARL: 16)."""
    hidden: int = 64
    """Width of the two hidden ReLU layers of the Q-network (EPyMARL's IQL: 64; CleanRL 120
    and 84)."""
    learning_rate: float = 5e-4
    """Adam step size, constant (EPyMARL's IQL: 5e-4; CleanRL 2.5e-4)."""
    buffer_size: int = 100_000
    """Replay capacity in drone transitions (CleanRL: 10,000 of one env; here ten times, for
    48 transitions a step)."""
    batch_size: int = 128
    """Transitions per minibatch."""
    gamma: float = 0.99
    """Discount."""
    tau: float = 1.0
    """Target update rate: 1 copies the online network (CleanRL), below 1 is Polyak
    averaging ``target = tau * online + (1 - tau) * target``."""
    target_network_frequency: int = 50
    """Vector steps between target updates (CleanRL: 500 env steps, i.e. 50 updates)."""
    start_e: float = 1.0
    """Epsilon at the start."""
    end_e: float = 0.05
    """Epsilon at the end of its decay and after."""
    exploration_fraction: float = 0.5
    """Fraction of the run's agent-steps over which epsilon decays linearly."""
    learning_starts: int = 10_000
    """Agent-steps before the first update (CleanRL: 10,000 env steps)."""
    train_frequency: int = 1
    """Vector steps between updates (CleanRL: 10 env steps; one vector step is 48)."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip (EPyMARL's ``grad_norm_clip``; Stable-Baselines3's DQN)."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (and one at the end)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        check_ranges(self, IQL_RANGES)
        if self.end_e > self.start_e:
            raise ConfigError(f"end_e: must be <= start_e ({self.start_e}), got {self.end_e}")

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The config keys (``--set`` routes these to training)."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every key."""
        return dataclasses.asdict(self)


def first_update_iteration(tc: Config, max_steps: int, rows: int) -> int:
    """The iteration (1-based) of a Q-learner's first update: at the first vector step ``s``
    (counted from 1, ``rows`` transitions each) with ``s x rows >= learning_starts`` that
    is a multiple of ``train_frequency``; its checkpoints from then on hold Adam's state."""
    first = max(1, -(-tc.learning_starts // rows))
    first = -(-first // tc.train_frequency) * tc.train_frequency
    return (first - 1) // max_steps + 1


def epsilon(tc: Config, agent_steps: int, total_steps: int) -> float:
    """Epsilon after ``agent_steps`` of a run of ``total_steps``: linear from ``start_e`` to
    ``end_e`` over ``exploration_fraction`` of the run, then ``end_e`` (CleanRL's
    ``linear_schedule``)."""
    duration = tc.exploration_fraction * total_steps
    slope = (tc.end_e - tc.start_e) / duration
    return max(slope * agent_steps + tc.start_e, tc.end_e)


# ---------------------------------------------------------------------- network
class QNetwork(SharedActor):
    """The Q-network every drone shares: ``[obs / obs_high, one_hot(drone id)]`` -> ``hidden``
    -> ``hidden`` -> 5 action values (ReLU; orthogonal weights of gain sqrt(2), the last
    layer's 1, zero biases), initialised from ``stream(seed, "deep_init")``.

    Attributes:
        obs_high: ``(F,) float32`` buffer, the observation space's upper bounds.
        q: the MLP from inputs (:meth:`inputs`) to action values.
    """

    def __init__(self, obs_high: np.ndarray, n_drones: int, hidden: int, seed: int) -> None:
        super().__init__(obs_high, n_drones)
        gen = init_generator(seed)
        self.q = nn.Sequential(
            layer(self.n_inputs, hidden, math.sqrt(2), gen),
            nn.ReLU(),
            layer(hidden, hidden, math.sqrt(2), gen),
            nn.ReLU(),
            layer(hidden, ckpt.N_ACTIONS, 1.0, gen),
        )

    def action_probs(self, obs: torch.Tensor, drone_ids: torch.Tensor) -> torch.Tensor:
        """``(M, 5)`` the greedy policy: the one-hot of the arg-max action value (ties: the
        lowest action index)."""
        q = self.q(self.inputs(obs, drone_ids))
        return nn.functional.one_hot(q.argmax(-1), ckpt.N_ACTIONS).to(q.dtype)


def build_network(manifest: dict[str, Any]) -> QNetwork:
    """The network of a checkpoint's manifest (weights as at initialisation)."""
    from stigmarl.vector import vector_env

    cfg = EnvConfig.from_dict(manifest["config"])
    tc = manifest_train_config(Config, manifest)
    env = vector_env(cfg, 1, manifest["features"])
    high = env.single_observation_space.high
    return QNetwork(high, cfg.n_drones, tc.hidden, manifest["seed"])


def update_target(target: QNetwork, online: QNetwork, tau: float) -> None:
    """Move ``target``'s weights to ``online``'s: a copy when ``tau`` is 1, else Polyak
    averaging ``tau * online + (1 - tau) * target`` (CleanRL's update)."""
    with torch.no_grad():
        for p_target, p in zip(target.parameters(), online.parameters(), strict=True):
            if tau == 1.0:
                p_target.copy_(p)
            else:
                p_target.mul_(1.0 - tau).add_(p, alpha=tau)


# ---------------------------------------------------------------------- replay buffer
class ReplayBuffer:
    """A ring of the last ``capacity`` drone transitions, numpy arrays (raw observations:
    the network scales them).

    Attributes:
        obs, next_obs: ``(capacity, F) float32``; action, drone: ``(capacity,) int64``;
        reward, done: ``(capacity,) float32``; count: ``(1,) int64``, transitions ever added
        (the write position is ``count % capacity``, the fill ``min(count, capacity)``).
    """

    def __init__(self, capacity: int, n_features: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, n_features), np.float32)
        self.next_obs = np.zeros((capacity, n_features), np.float32)
        self.action = np.zeros(capacity, np.int64)
        self.drone = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.count = np.zeros(1, np.int64)

    @staticmethod
    def n_bytes(capacity: int, n_features: int) -> int:
        """Bytes of a buffer of ``capacity`` transitions of ``n_features``."""
        return capacity * (2 * n_features * 4 + 8 + 8 + 4 + 4)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array by name (a checkpoint saves them as ``replay.<name>``)."""
        names = ("obs", "next_obs", "action", "drone", "reward", "done", "count")
        return {name: getattr(self, name) for name in names}

    @property
    def size(self) -> int:
        """Transitions held."""
        return int(min(self.count[0], self.capacity))

    def add(self, obs, action, reward, next_obs, done, drone) -> None:  # noqa: ANN001
        """Append ``k`` transitions (arrays of ``k`` rows), overwriting the oldest."""
        rows = (self.count[0] + np.arange(len(action))) % self.capacity
        self.obs[rows], self.next_obs[rows] = obs, next_obs
        self.action[rows], self.drone[rows] = action, drone
        self.reward[rows], self.done[rows] = reward, done
        self.count[0] += len(action)

    def sample(self, rng: np.random.Generator, k: int) -> tuple[torch.Tensor, ...]:
        """``k`` transitions drawn uniformly with replacement by ``rng``: ``(obs, action,
        reward, next_obs, done, drone)`` tensors."""
        rows = rng.integers(0, self.size, k)
        picked = (self.obs, self.action, self.reward, self.next_obs, self.done, self.drone)
        return tuple(torch.from_numpy(a[rows]) for a in picked)


# ---------------------------------------------------------------------- training
def check_replay(train_config: Config, n_features: int) -> None:
    """One-line :class:`ConfigError` unless a replay buffer of ``buffer_size`` transitions of
    ``n_features`` fits :data:`REPLAY_LIMIT`."""
    size = train_config.buffer_size
    replay_bytes = ReplayBuffer.n_bytes(size, n_features)
    if replay_bytes > REPLAY_LIMIT:
        raise ConfigError(
            f"buffer_size: {size} transitions take {replay_bytes / 1e6:.0f} MB, over "
            f"the {REPLAY_LIMIT / 1e6:.0f} MB limit (iql.REPLAY_LIMIT); use buffer_size <= "
            f"{REPLAY_LIMIT // ReplayBuffer.n_bytes(1, n_features)}"
        )


def check_fits(method: str, config: EnvConfig, train_config: Config) -> None:
    """One-line :class:`ConfigError` unless a run fits the memory limits (its replay buffer:
    :func:`check_replay`); what a protocol or study checks before it plans any job."""
    check_replay(train_config, n_features(method, config))


def train(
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
    """Train IQL for ``method`` (a deep registry row with this learner) into ``out``.

    Args:
        method, seed: the registered deep method and the run's root seed.
        config: env config (global comm, as tabular training, SPEC §10).
        train_config: hyper-parameters (:class:`Config`).
        out: output folder (:mod:`stigmarl.deep.checkpoints`), locked for the run.
        resume: continue from the checkpoint in ``out``; force: start over in it.
        on_iteration: called with ``(agent_steps_done, agent_steps_total, log row)`` after
            each iteration (progress bars).
    """
    from stigmarl.vector import vector_env

    tc, out = train_config, Path(out)
    row = check_run(__name__, method, seed, tc, out, resume)
    B, N, T = tc.num_envs, config.n_drones, config.max_steps
    M = B * N  # drones of all worlds: the rows of a vector step, world-major
    envs = vector_env(config, B, row.features, seed=0)
    F = envs.n_features
    check_replay(tc, F)
    fields_ = manifest_fields(row, seed, config, F, tc)
    run = TrainingRun(out, fields_, LOG_COLUMNS, config, tc, on_iteration)
    batch, iterations, total = run.batch, run.iterations, run.total  # (T x B x N an iteration)
    q_net = build_network(fields_)
    target = build_network(fields_)
    target.load_state_dict(q_net.state_dict())
    optimizer = torch.optim.Adam(q_net.parameters(), lr=tc.learning_rate)
    buffer = ReplayBuffer(tc.buffer_size, F)
    # the training state a checkpoint holds besides the online weights and Adam's: views of
    # the target's weights and of the buffer's arrays (a resume fills them in place)
    train_state = {f"target.{k}": v for k, v in target.state_dict().items()}
    train_state.update({f"replay.{k}": torch.from_numpy(v) for k, v in buffer.arrays().items()})

    def check_replay_count(iterations_done: int) -> None:
        if not 0 <= buffer.count[0] <= iterations_done * batch:
            raise ModelError("--resume: the checkpoint's replay count does not fit its run")

    bounds = {"replay.action": (0, ckpt.N_ACTIONS - 1), "replay.drone": (0, N - 1)}
    with run:
        start = run.begin(
            resume,
            force,
            q_net,
            optimizer,
            train_state,
            bounds=bounds,
            check=check_replay_count,
            adam_from=first_update_iteration(tc, T, M),
        )
        ids = torch.arange(N).repeat(B)  # (M,) drone id of each row
        drone_ids = ids.numpy()
        if start < iterations:  # (a cold cache: the compiler's memory apart)
            envs.compile_apart()
        for it in range(start, iterations):
            # --- one episode of every world, an update every train_frequency steps
            env_seed = int(stream(seed, "deep_env", it).integers(0, 2**62))
            obs, _ = envs.reset(seed=env_seed)
            policy_rng = stream(seed, "deep_policy", it)
            explore = policy_rng.random((T, M))
            random_action = policy_rng.integers(0, ckpt.N_ACTIONS, (T, M))
            minibatch_rng = stream(seed, "deep_minibatch", it)
            alive = np.ones(M, dtype=bool)  # False once a drone has failed (fault models)
            reward_sum = 0.0
            losses, q_means = [], []
            for t in range(T):
                steps_done = it * T + t  # vector steps before this one
                eps = epsilon(tc, steps_done * M, total)
                flat_obs = obs.reshape(M, F)
                with torch.no_grad():
                    q = q_net.q(q_net.inputs(torch.from_numpy(flat_obs), ids))
                greedy = q.argmax(-1).numpy()
                action = np.where(explore[t] < eps, random_action[t], greedy)
                step = envs.step(action.reshape(B, N))
                next_obs = step.info.get("final_obs", step.obs).reshape(M, F)
                reward = step.rewards.reshape(M)
                done = np.broadcast_to(step.terminated.reshape(B, -1), (B, N)).reshape(M)
                buffer.add(
                    flat_obs[alive],
                    action[alive],
                    reward[alive],
                    next_obs[alive],
                    done[alive],
                    drone_ids[alive],
                )
                reward_sum += float(reward.sum())
                alive &= ~done
                obs = step.obs

                steps_done += 1
                if steps_done * M >= tc.learning_starts and steps_done % tc.train_frequency == 0:
                    b_obs, b_act, b_rew, b_next, b_done, b_id = buffer.sample(
                        minibatch_rng, tc.batch_size
                    )
                    with torch.no_grad():  # double Q: the online net picks, the target values
                        x_next = q_net.inputs(b_next, b_id)
                        next_action = q_net.q(x_next).argmax(-1, keepdim=True)
                        next_q = target.q(x_next).gather(1, next_action)[:, 0]
                        td_target = b_rew + tc.gamma * (1.0 - b_done) * next_q
                    q_taken = q_net.q(q_net.inputs(b_obs, b_id)).gather(1, b_act[:, None])[:, 0]
                    loss = nn.functional.smooth_l1_loss(q_taken, td_target)
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(q_net.parameters(), tc.max_grad_norm)
                    optimizer.step()
                    losses.append(loss.detach())
                    q_means.append(q_taken.detach().mean())
                if steps_done % tc.target_network_frequency == 0:
                    update_target(target, q_net, tc.tau)

            # --- log and checkpoint
            done_it = it + 1
            td_loss = float(torch.stack(losses).mean()) if losses else math.nan
            q_mean = float(torch.stack(q_means).mean()) if q_means else math.nan
            run.end_iteration((done_it, done_it * batch, eps, reward_sum / B, td_loss, q_mean))
    return run.result()
