"""QMIX and VDN: IQL's shared Q-network, trained on the team reward through a mixer (issue 13,
item 3).

Every drone acts greedily on its own Q-values, from IQL's network (:class:`stigmarl.deep.iql.
QNetwork`: ``[obs / obs_high, one_hot(drone id)]`` -> 64 -> 64 -> 5, shared by the drones),
but the values are learnt jointly: the chosen actions' values ``Q_i(o_i, a_i)`` of the ``N``
drones of a world are mixed into one team value ``Q_tot``, regressed on the team reward (the
sum of the drones' rewards):

    Q_tot = mixer(Q_1(a_1), ..., Q_N(a_N); s)
    target = r_team + gamma (1 - done) Q_tot_target(Q'_1(a'_1), ..., Q'_N(a'_N); s')

with double-Q as IQL's: each drone's ``a'_i`` is the online network's arg-max, valued by the
target network, and the target mixer mixes them. The mixer is

- ``vdn`` (:class:`VDNMixer`): the sum ``Q_tot = sum_i Q_i`` (Sunehag et al. 2018,
  "Value-Decomposition Networks For Cooperative Multi-Agent Learning"); it has no weights
  and reads no state;
- ``qmix`` (:class:`QMixer`): Rashid et al. 2018 ("QMIX: Monotonic Value Function
  Factorisation for Deep Multi-Agent Reinforcement Learning"): a two-layer network of the
  ``N`` values whose weights and biases are made from the world's global state by
  hypernetworks; the weights are non-negative (absolute values), so ``dQ_tot / dQ_i >= 0``
  and each drone's greedy action is the team's. Its hidden layer is ELU, the last layer's
  bias a small state network (``V(s)``), the embed width 32 and the hypernetworks' hidden
  width 64 (EPyMARL's ``qmix.yaml``: ``mixing_embed_dim: 32``, ``hypernet_layers: 2``,
  ``hypernet_embed: 64``; JaxMARL's QMIX: ``MIXER_EMBEDDING_DIM: 32``,
  ``MIXER_HYPERNET_HIDDEN_DIM: 64``).

The global state is the vector env's :meth:`~stigmarl.vector.VectorEnv.state` ``(11, H,
W)`` (MAPPO's critic input, :mod:`stigmarl.deep.mappo`). Flattening it would give the
hypernetworks ``11 H W`` inputs (17,600 on the paper's 40 x 40 grid), so it goes through
MAPPO's small conv net first (two 3 x 3 convolutions of stride 2, 16 and 32 channels, then
a linear layer to 64 and ReLU): that shared torso is the hypernetworks' first layer, and
each hypernetwork a linear layer on it.

Failed drones (fault models): a drone that has failed acts no more, so its term is masked
out of the mix: ``Q_i`` is replaced by 0 for a drone not flying at the transition's start
(and ``Q'_i`` for one not flying at its end). For VDN that drops it from the sum; for QMIX
a zero input adds nothing through its non-negative weights. The team reward still counts
every drone's reward (the failing step's included).

The replay buffer (:class:`JointReplayBuffer`) holds joint transitions, one per world and
vector step: the ``N`` drones' observations, actions and flying masks, the team reward,
``done``, the next observations and masks, and for QMIX the global states before and after
(the state is most of a transition's bytes: 6.3 kB on smoke, 70 kB on the paper's grid). A
minibatch is ``batch_size`` such world-steps. Everything else is IQL's loop (:mod:`stigmarl.
deep.iql`): an iteration is one episode of every world, epsilon-greedy actions on its linear
schedule (:func:`~stigmarl.deep.iql.epsilon`), an update every ``train_frequency`` vector
steps once ``learning_starts`` agent-steps are done, the target copied (or Polyak-averaged)
every ``target_network_frequency`` vector steps (:func:`~stigmarl.deep.iql.update_target`,
the mixer with the Q-network), the Huber loss, the gradient norm clipped, the same named
streams, and exact resume with the target network and the buffer as ``train.*`` tensors.

One module for both: VDN is this loop with the sum for a mixer. :mod:`stigmarl.deep.vdn` is
its learner module (its own ``Config``, without the mixer's sizes), so that each registry row
names a learner whose ``Config`` is its own. The trained policy is IQL's greedy one
(:meth:`QMixNetwork.action_probs`); the mixer is used in training only. Not here: recurrent
agents (EPyMARL's and JaxMARL's are GRUs), episode-batched sampling.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from stigmarl.checkpoints import ModelError
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.deep import checkpoints as ckpt
from stigmarl.deep import import_torch, iql
from stigmarl.deep.iql import (
    LOG_COLUMNS,
    REPLAY_LIMIT,
    QNetwork,
    epsilon,
    n_features,
    update_target,
)
from stigmarl.deep.mappo import state_conv
from stigmarl.deep.ppo import (
    TrainResult,
    check_run,
    layer,
    manifest_fields,
    manifest_train_config,
)
from stigmarl.deep.record import TrainingRun
from stigmarl.env import STATE_CHANNELS
from stigmarl.seeding import stream

torch = import_torch()
nn = torch.nn

__all__ = [
    "LOG_COLUMNS",
    "Config",
    "FactorisedConfig",
    "JointReplayBuffer",
    "QMixNetwork",
    "QMixer",
    "TrainResult",
    "VDNMixer",
    "build_factorised",
    "build_network",
    "check_fits",
    "check_joint_replay",
    "train",
    "train_factorised",
]


@dataclass(frozen=True)
class FactorisedConfig(iql.Config):
    """The hyper-parameters QMIX and VDN share: IQL's (:class:`stigmarl.deep.iql.Config`,
    its checks and defaults, which EPyMARL's QMIX and VDN share: ``hidden_dim`` 64, step size
    5e-4, gamma 0.99, epsilon 1 -> 0.05, ``grad_norm_clip`` 10), but the buffer and the
    minibatch count joint transitions (world-steps, ``n_drones`` agent-steps each), and the
    Q-values are learnt through the mixer ``mixer`` (a class constant)."""

    mixer: ClassVar[str] = "vdn"

    buffer_size: int = 5_000
    """Replay capacity in joint transitions (world-steps; EPyMARL: 5,000 episodes; here
    5,000 steps, 66 MB on smoke with QMIX's states)."""
    batch_size: int = 128
    """Joint transitions per minibatch (EPyMARL: 32 episodes; here 128 world-steps, as
    IQL's 128 transitions)."""


@dataclass(frozen=True)
class Config(FactorisedConfig):
    """QMIX hyper-parameters: the shared ones (:class:`FactorisedConfig`) and the mixer's
    sizes."""

    mixer: ClassVar[str] = "qmix"

    mixing_embed_dim: int = 32
    """Width of the mixing network's hidden (ELU) layer (EPyMARL, JaxMARL: 32)."""
    hypernet_embed: int = 64
    """Width of the hypernetworks' shared hidden layer, on the state's conv features
    (EPyMARL's ``hypernet_embed``, JaxMARL's hypernet hidden dim: 64)."""
    state_channels: int = 16
    """Channels of the state conv net's first layer; the second has twice as many (MAPPO's
    ``critic_channels``)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("mixing_embed_dim", "hypernet_embed", "state_channels"):
            if getattr(self, key) > 1024:
                raise ConfigError(f"{key}: must be <= 1024, got {getattr(self, key)}")


# ---------------------------------------------------------------------- networks
class VDNMixer(nn.Module):
    """``Q_tot = sum_i Q_i`` (VDN): no weights, no state."""

    uses_state = False

    def forward(self, q: torch.Tensor, states: torch.Tensor | None) -> torch.Tensor:
        """``(K,)`` the team values of ``q (K, N)``."""
        return q.sum(-1)


class QMixer(nn.Module):
    """QMIX's monotonic mixing network (module docstring): for a world in state ``s``,

        z = ReLU(linear(conv(s / state_high)))                     (hypernet_embed)
        h = ELU(q @ |W1(z)| + b1(z))                               (embed)
        Q_tot = h @ |w2(z)| + V(z),  V(z) = linear(ReLU(linear(z)))

    ``W1 (N, embed)``, ``b1``, ``w2 (embed,)`` each a linear layer on ``z``; the absolute
    values make the weights non-negative (Rashid et al. 2018, EPyMARL's ``QMixer``).

    Attributes:
        state_high: ``(11, 1, 1) float32`` buffer, the global state's upper bound per channel.
        state_net: the conv net of a state to ``z``, the hypernetworks' shared first layer.
        hyper_w1, hyper_b1, hyper_w2: the hypernetworks of the two layers' weights and bias.
        hyper_v: the state value network, the last layer's bias.
    """

    uses_state = True

    def __init__(
        self,
        state_high: np.ndarray,
        n_drones: int,
        embed: int,
        hypernet_embed: int,
        channels: int,
        gen: torch.Generator,
    ) -> None:
        super().__init__()
        c, h, w = state_high.shape
        per_channel = np.ascontiguousarray(state_high[:, :1, :1], dtype=np.float32)
        self.register_buffer("state_high", torch.from_numpy(per_channel))
        self.n_drones, self.embed = n_drones, embed
        flat = 2 * channels * -(-h // 4) * -(-w // 4)
        self.state_net = nn.Sequential(
            state_conv(c, channels, gen),
            nn.ReLU(inplace=True),
            state_conv(channels, 2 * channels, gen),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            layer(flat, hypernet_embed, math.sqrt(2), gen),
            nn.ReLU(inplace=True),
        )
        self.hyper_w1 = layer(hypernet_embed, n_drones * embed, 1.0, gen)
        self.hyper_b1 = layer(hypernet_embed, embed, 1.0, gen)
        self.hyper_w2 = layer(hypernet_embed, embed, 1.0, gen)
        self.hyper_v = nn.Sequential(
            layer(hypernet_embed, embed, math.sqrt(2), gen), nn.ReLU(), layer(embed, 1, 1.0, gen)
        )

    def forward(self, q: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """``(K,)`` the team values of ``q (K, N)`` in the worlds' states ``(K, 11, H, W)``."""
        k = q.shape[0]
        z = self.state_net(states / self.state_high)
        w1 = self.hyper_w1(z).abs().view(k, self.n_drones, self.embed)
        b1 = self.hyper_b1(z).view(k, 1, self.embed)
        hidden = nn.functional.elu(torch.bmm(q.view(k, 1, self.n_drones), w1) + b1)
        w2 = self.hyper_w2(z).abs().view(k, self.embed, 1)
        return torch.bmm(hidden, w2).view(k) + self.hyper_v(z).view(k)


class QMixNetwork(nn.Module):
    """The trained pair: IQL's shared Q-network (``agent``, from ``stream(seed,
    "deep_init")``) and a mixer (``mixer``; QMIX's weights from sub-stream 1 of that
    stream). Only :meth:`action_probs`, the agent's greedy policy, is used once trained."""

    def __init__(self, agent: QNetwork, mixer: nn.Module) -> None:
        super().__init__()
        self.agent = agent
        self.mixer = mixer

    def action_probs(self, obs: torch.Tensor, drone_ids: torch.Tensor) -> torch.Tensor:
        """``(M, 5)`` the greedy policy (:meth:`stigmarl.deep.iql.QNetwork.action_probs`)."""
        return self.agent.action_probs(obs, drone_ids)

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """``(K, N, 5)`` every drone's action values, ``obs (K, N, F)`` of ``K`` worlds."""
        k, n, f = obs.shape
        ids = torch.arange(n).repeat(k)
        return self.agent.q(self.agent.inputs(obs.reshape(k * n, f), ids)).view(k, n, -1)


def build_factorised(config_class: type[FactorisedConfig], manifest: dict[str, Any]):  # noqa: ANN201
    """The :class:`QMixNetwork` of a checkpoint's manifest (weights as at initialisation),
    its mixer ``config_class.mixer``."""
    from stigmarl.vector import vector_env

    cfg = EnvConfig.from_dict(manifest["config"])
    tc = manifest_train_config(config_class, manifest)
    env = vector_env(cfg, 1, manifest["features"])
    seed = manifest["seed"]
    agent = QNetwork(env.single_observation_space.high, cfg.n_drones, tc.hidden, seed)
    if config_class.mixer == "qmix":
        rng = stream(seed, "deep_init", 1)
        gen = torch.Generator().manual_seed(int(rng.integers(0, 2**63 - 1)))
        state_high = env.state_space.high[0]
        mixer = QMixer(
            state_high, cfg.n_drones, tc.mixing_embed_dim, tc.hypernet_embed, tc.state_channels, gen
        )
    else:
        mixer = VDNMixer()
    return QMixNetwork(agent, mixer)


def build_network(manifest: dict[str, Any]) -> QMixNetwork:
    """The QMIX network of a checkpoint's manifest (weights as at initialisation)."""
    return build_factorised(Config, manifest)


# ---------------------------------------------------------------------- replay buffer
class JointReplayBuffer:
    """A ring of the last ``capacity`` joint transitions (one world's step), numpy arrays.

    Attributes:
        obs, next_obs: ``(capacity, N, F) float32``; action: ``(capacity, N) int64``;
        flying, next_flying: ``(capacity, N) float32``, 1 for a drone not failed at the
        transition's start and end; reward (team), done: ``(capacity,) float32``; state,
        next_state: ``(capacity, 11, H, W) float32`` when the mixer reads the state, else
        None; count: ``(1,) int64``, transitions ever added (the write position is ``count %
        capacity``, the fill ``min(count, capacity)``).
    """

    def __init__(
        self, capacity: int, n_drones: int, n_features: int, state_shape: tuple | None
    ) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, n_drones, n_features), np.float32)
        self.next_obs = np.zeros((capacity, n_drones, n_features), np.float32)
        self.action = np.zeros((capacity, n_drones), np.int64)
        self.flying = np.zeros((capacity, n_drones), np.float32)
        self.next_flying = np.zeros((capacity, n_drones), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.state = self.next_state = None
        if state_shape is not None:
            self.state = np.zeros((capacity, *state_shape), np.float32)
            self.next_state = np.zeros((capacity, *state_shape), np.float32)
        self.count = np.zeros(1, np.int64)

    @staticmethod
    def n_bytes(capacity: int, n_drones: int, n_features: int, state_size: int) -> int:
        """Bytes of a buffer of ``capacity`` transitions (``state_size`` floats a state, 0
        without states)."""
        per_drone = 2 * n_features * 4 + 8 + 2 * 4
        return capacity * (n_drones * per_drone + 4 + 4 + 2 * state_size * 4)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array by name (a checkpoint saves them as ``replay.<name>``)."""
        names = ["obs", "next_obs", "action", "flying", "next_flying", "reward", "done"]
        if self.state is not None:
            names += ["state", "next_state"]
        return {name: getattr(self, name) for name in [*names, "count"]}

    @property
    def size(self) -> int:
        """Transitions held."""
        return int(min(self.count[0], self.capacity))

    def add(self, **rows: np.ndarray) -> None:
        """Append ``k`` transitions: every array of :meth:`arrays` but ``count`` by name, ``k``
        rows each, overwriting the oldest."""
        k = len(rows["reward"])
        at = (self.count[0] + np.arange(k)) % self.capacity
        for name, array in self.arrays().items():
            if name != "count":
                array[at] = rows[name]
        self.count[0] += k

    def sample(self, rng: np.random.Generator, k: int) -> dict[str, torch.Tensor]:
        """``k`` transitions drawn uniformly with replacement by ``rng``, tensors by name."""
        at = rng.integers(0, self.size, k)
        return {n: torch.from_numpy(a[at]) for n, a in self.arrays().items() if n != "count"}


# ---------------------------------------------------------------------- training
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
    """Train QMIX for ``method`` into ``out`` (arguments as :func:`train_factorised`)."""
    return train_factorised(
        __name__,
        method,
        seed,
        config,
        train_config,
        out,
        resume=resume,
        force=force,
        on_iteration=on_iteration,
    )


def check_joint_replay(
    train_config: FactorisedConfig, n_drones: int, n_features: int, state_size: int
) -> None:
    """One-line :class:`ConfigError` unless a joint replay buffer of ``buffer_size``
    world-steps (``state_size`` floats a state, 0 for VDN) fits :data:`~stigmarl.deep.iql.
    REPLAY_LIMIT`."""
    size = train_config.buffer_size
    replay_bytes = JointReplayBuffer.n_bytes(size, n_drones, n_features, state_size)
    per = JointReplayBuffer.n_bytes(1, n_drones, n_features, state_size)
    if per > REPLAY_LIMIT:  # (no buffer size helps)
        raise ConfigError(
            f"height, width: one joint transition takes {per / 1e6:.0f} MB, over the "
            f"{REPLAY_LIMIT / 1e6:.0f} MB limit (iql.REPLAY_LIMIT): the world is too large"
        )
    if replay_bytes > REPLAY_LIMIT:
        raise ConfigError(
            f"buffer_size: {size} joint transitions take {replay_bytes / 1e6:.0f} MB, "
            f"over the {REPLAY_LIMIT / 1e6:.0f} MB limit (iql.REPLAY_LIMIT); use buffer_size "
            f"<= {REPLAY_LIMIT // per}"
        )


def check_fits(method: str, config: EnvConfig, train_config: FactorisedConfig) -> None:
    """One-line :class:`ConfigError` unless a run fits the memory limits (its joint replay
    buffer: :func:`check_joint_replay`; QMIX's holds the states before and after each step);
    what a protocol or study checks before it plans any job."""
    with_states = type(train_config).mixer == "qmix"
    state_size = len(STATE_CHANNELS) * config.height * config.width if with_states else 0
    F = n_features(method, config)
    check_joint_replay(train_config, config.n_drones, F, state_size)


def train_factorised(
    learner: str,
    method: str,
    seed: int,
    config: EnvConfig,
    train_config: FactorisedConfig,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    on_iteration: Callable[[int, int, tuple], None] | None = None,
) -> TrainResult:
    """Train QMIX or VDN (the mixer of ``train_config``'s class) for ``method`` into ``out``.

    Args:
        learner: the learner module (``stigmarl.deep.qmix`` or ``stigmarl.deep.vdn``) that
            must train ``method`` and whose ``Config`` ``train_config`` must be.
        method, seed: the registered deep method and the run's root seed.
        config: env config (global comm, as tabular training, SPEC §10).
        train_config: hyper-parameters.
        out: output folder (:mod:`stigmarl.deep.checkpoints`), locked for the run.
        resume: continue from the checkpoint in ``out``; force: start over in it.
        on_iteration: called with ``(agent_steps_done, agent_steps_total, log row)`` after
            each iteration (progress bars).
    """
    from stigmarl.vector import vector_env

    tc, out = train_config, Path(out)
    row = check_run(learner, method, seed, tc, out, resume)
    B, N, T = tc.num_envs, config.n_drones, config.max_steps
    M = B * N  # drones of all worlds
    envs = vector_env(config, B, row.features, seed=0)
    F = envs.n_features
    uses_state = type(tc).mixer == "qmix"
    state_shape = envs.state_space.shape[1:] if uses_state else None
    state_size = int(np.prod(state_shape)) if uses_state else 0
    check_joint_replay(tc, N, F, state_size)
    module = row.learner_module()
    fields_ = manifest_fields(row, seed, config, F, tc)
    run = TrainingRun(out, fields_, LOG_COLUMNS, config, tc, on_iteration)
    batch, iterations, total = run.batch, run.iterations, run.total  # (T x B x N an iteration)
    net = module.build_network(fields_)
    target = module.build_network(fields_)
    target.load_state_dict(net.state_dict())
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.learning_rate)
    buffer = JointReplayBuffer(tc.buffer_size, N, F, state_shape)
    # the training state a checkpoint holds besides the online weights and Adam's: views of
    # the target's weights and of the buffer's arrays (a resume fills them in place)
    train_state = {f"target.{k}": v for k, v in target.state_dict().items()}
    train_state.update({f"replay.{k}": torch.from_numpy(v) for k, v in buffer.arrays().items()})

    def check_replay_count(iterations_done: int) -> None:
        if not 0 <= buffer.count[0] <= iterations_done * T * B:
            raise ModelError("--resume: the checkpoint's replay count does not fit its run")

    bounds = {"replay.action": (0, ckpt.N_ACTIONS - 1)}
    with run:
        start = run.begin(
            resume,
            force,
            net,
            optimizer,
            train_state,
            bounds=bounds,
            check=check_replay_count,
            adam_from=iql.first_update_iteration(tc, T, M),
        )
        if start < iterations:  # (a cold cache: the compiler's memory apart)
            envs.compile_apart(state=uses_state)
        for it in range(start, iterations):
            # --- one episode of every world, an update every train_frequency steps
            env_seed = int(stream(seed, "deep_env", it).integers(0, 2**62))
            obs, _ = envs.reset(seed=env_seed)
            state = envs.state() if uses_state else None
            policy_rng = stream(seed, "deep_policy", it)
            explore = policy_rng.random((T, B, N))
            random_action = policy_rng.integers(0, ckpt.N_ACTIONS, (T, B, N))
            minibatch_rng = stream(seed, "deep_minibatch", it)
            flying = np.ones((B, N), np.float32)  # 0 once a drone has failed (fault models)
            reward_sum = 0.0
            losses, q_means = [], []
            for t in range(T):
                steps_done = it * T + t  # vector steps before this one
                eps = epsilon(tc, steps_done * M, total)
                with torch.no_grad():
                    greedy = net.q_values(torch.from_numpy(obs)).argmax(-1).numpy()
                action = np.where(explore[t] < eps, random_action[t], greedy)
                step = envs.step(action)
                ended = np.broadcast_to(step.terminated.reshape(B, -1), (B, N))
                next_flying = flying * ~ended
                next_state = envs.state() if uses_state else None
                team_reward = step.rewards.sum(axis=1)
                rows = {
                    "obs": obs,
                    "next_obs": step.info.get("final_obs", step.obs),
                    "action": action,
                    "flying": flying,
                    "next_flying": next_flying,
                    "reward": team_reward,
                    "done": np.full(B, t == T - 1),  # every world's episode ends together
                }
                if uses_state:
                    rows.update(state=state, next_state=next_state)
                buffer.add(**rows)
                reward_sum += float(team_reward.sum())
                obs, state, flying = step.obs, next_state, next_flying

                steps_done += 1
                if (
                    steps_done * B * N >= tc.learning_starts
                    and steps_done % tc.train_frequency == 0
                ):
                    b = buffer.sample(minibatch_rng, tc.batch_size)
                    with torch.no_grad():  # double Q: the online net picks, the target values
                        next_action = net.q_values(b["next_obs"]).argmax(-1, keepdim=True)
                        next_q = target.q_values(b["next_obs"]).gather(2, next_action)[..., 0]
                        next_tot = target.mixer(next_q * b["next_flying"], b.get("next_state"))
                        td_target = b["reward"] + tc.gamma * (1.0 - b["done"]) * next_tot
                    q_taken = net.q_values(b["obs"]).gather(2, b["action"][..., None])[..., 0]
                    q_tot = net.mixer(q_taken * b["flying"], b.get("state"))
                    loss = nn.functional.smooth_l1_loss(q_tot, td_target)
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(net.parameters(), tc.max_grad_norm)
                    optimizer.step()
                    losses.append(loss.detach())
                    q_means.append(q_tot.detach().mean())
                if steps_done % tc.target_network_frequency == 0:
                    update_target(target, net, tc.tau)

            # --- log and checkpoint
            done_it = it + 1
            td_loss = float(torch.stack(losses).mean()) if losses else math.nan
            q_mean = float(torch.stack(q_means).mean()) if q_means else math.nan
            run.end_iteration((done_it, done_it * batch, eps, reward_sum / B, td_loss, q_mean))
    return run.result()
