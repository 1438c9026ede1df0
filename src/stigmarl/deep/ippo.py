"""IPPO: independent PPO with one actor-critic shared by every drone (issue 13, item 3).

Each drone acts on its own observation (the method's feature set from the vector env,
scaled to ``[0, 1]``) plus a one-hot of its drone id; one actor and one critic MLP are
shared by all drones, and every drone's transitions are PPO samples of their own (de Witt et
al. 2020, "Is independent learning all you need in the StarCraft multi-agent challenge?";
JaxMARL's and EPyMARL's IPPO share parameters the same way). The loop follows CleanRL's
``ppo.py``: collect a rollout from ``num_envs`` worlds of :func:`stigmarl.vector_env`,
compute GAE advantages, then ``update_epochs`` passes of clipped-surrogate minibatch updates.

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
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from stigmarl.checkpoints import ModelError
from stigmarl.config import ConfigError, EnvConfig
from stigmarl.deep import TORCH_THREADS, import_torch
from stigmarl.deep import checkpoints as ckpt
from stigmarl.deep.rollout import sample_actions
from stigmarl.io import folder_lock
from stigmarl.methods import get_method
from stigmarl.seeding import stream

torch = import_torch()
nn = torch.nn

__all__ = ["LOG_COLUMNS", "ActorCritic", "Config", "TrainResult", "build_network", "train"]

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


@dataclass(frozen=True)
class Config:
    """IPPO hyper-parameters. Defaults: CleanRL ``ppo.py`` (Huang et al. 2022), whose values
    JaxMARL's IPPO configs (``baselines/IPPO/config``) share, unless said otherwise."""

    total_steps: int = 2_000_000
    """Agent-steps (drone transitions) to train on, rounded up to whole iterations."""
    num_envs: int = 16
    """Worlds of the vector env per rollout (JaxMARL IPPO: 16; CleanRL: 4)."""
    hidden: int = 64
    """Width of the two hidden tanh layers of the actor and of the critic (CleanRL: 64)."""
    learning_rate: float = 5e-4
    """Adam step size, annealed linearly to 0 (EPyMARL IPPO: 5e-4; CleanRL 2.5e-4 learns
    too slowly on the short budgets of the smoke preset)."""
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
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "bool":
                if not isinstance(v, bool):
                    raise ConfigError(f"{f.name}: expected true or false, got {v!r}")
            elif f.type == "int":
                if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10**12:
                    raise ConfigError(f"{f.name}: expected an integer in [1, 1e12], got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{f.name}: expected a finite number, got {v!r}")
            else:
                object.__setattr__(self, f.name, float(v))
        if self.num_envs > 4096 or self.hidden > 4096:
            raise ConfigError("num_envs and hidden: must be <= 4096")
        for key in ("learning_rate", "clip_coef", "max_grad_norm"):
            if getattr(self, key) <= 0:
                raise ConfigError(f"{key}: must be > 0, got {getattr(self, key)}")
        for key in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise ConfigError(f"{key}: must be in [0, 1], got {getattr(self, key)}")
        for key in ("ent_coef", "vf_coef"):
            if getattr(self, key) < 0:
                raise ConfigError(f"{key}: must be >= 0, got {getattr(self, key)}")

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """The config keys (``--set`` routes these to training)."""
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every key."""
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------- network
def _layer(n_in: int, n_out: int, std: float, gen: torch.Generator) -> nn.Linear:
    """A linear layer with orthogonal weights of gain ``std`` and zero bias (CleanRL)."""
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, std, generator=gen)
    nn.init.zeros_(layer.bias)
    return layer


class ActorCritic(nn.Module):
    """The shared actor and critic: ``[obs / obs_high, one_hot(drone id)]`` -> 64 -> 64 -> out.

    Attributes:
        obs_high: ``(F,) float32`` buffer, the observation space's upper bounds.
        actor: MLP to ``(5,)`` action logits; critic: MLP to ``(1,)`` the value.
    """

    def __init__(self, obs_high: np.ndarray, n_drones: int, hidden: int, seed: int) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(_torch_seed(stream(seed, "deep_init")))
        n_in = len(obs_high) + n_drones
        self.n_drones = n_drones
        self.register_buffer("obs_high", torch.as_tensor(obs_high, dtype=torch.float32))
        self.critic = nn.Sequential(
            _layer(n_in, hidden, math.sqrt(2), gen),
            nn.Tanh(),
            _layer(hidden, hidden, math.sqrt(2), gen),
            nn.Tanh(),
            _layer(hidden, 1, 1.0, gen),
        )
        self.actor = nn.Sequential(
            _layer(n_in, hidden, math.sqrt(2), gen),
            nn.Tanh(),
            _layer(hidden, hidden, math.sqrt(2), gen),
            nn.Tanh(),
            _layer(hidden, 5, 0.01, gen),
        )

    def inputs(self, obs: torch.Tensor, drone_ids: torch.Tensor) -> torch.Tensor:
        """``(M, F + N)`` network inputs of ``obs (M, F) float32`` and ``drone_ids (M,)``."""
        one_hot = nn.functional.one_hot(drone_ids, self.n_drones).to(torch.float32)
        return torch.cat([obs / self.obs_high, one_hot], dim=-1)

    def action_probs(self, obs: torch.Tensor, drone_ids: torch.Tensor) -> torch.Tensor:
        """``(M, 5)`` the policy's action probabilities (the deployed policy)."""
        return torch.softmax(self.actor(self.inputs(obs, drone_ids)), dim=-1)


def _torch_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**63 - 1))


def build_network(manifest: dict[str, Any]) -> ActorCritic:
    """The network of a checkpoint's manifest (weights as at initialisation)."""
    from stigmarl.vector import vector_env

    cfg = EnvConfig.from_dict(manifest["config"])
    tc = Config(**manifest["train_config"])
    env = vector_env(cfg, 1, manifest["features"])
    high = env.single_observation_space.high
    return ActorCritic(high, cfg.n_drones, tc.hidden, manifest["seed"])


# ---------------------------------------------------------------------- training
@dataclass(frozen=True)
class TrainResult:
    """Summary of a finished run."""

    out: Path
    iterations: int
    agent_steps: int
    resumed_from: int
    wall_seconds: float
    final: dict[str, float]


def _log_row(values: tuple) -> str:
    return ",".join(str(v) if isinstance(v, int) else repr(v) for v in values) + "\n"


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
    """Train IPPO for ``method`` (a deep registry row with this learner) into ``out``.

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

    row = get_method(method)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed: must be a non-negative integer, got {seed!r}")
    tc, out = train_config, Path(out)
    if out.exists() and not out.is_dir():
        raise ModelError(f"--out: {out} exists and is not a folder")
    if resume and not out.is_dir():
        raise ModelError(f"--resume: {out} has no checkpoint (manifest.json) to resume")
    B, N, T = tc.num_envs, config.n_drones, config.max_steps
    envs = vector_env(config, B, row.features, seed=0)
    F = envs.n_features
    batch = T * B * N  # agent-steps per iteration
    iterations = -(-tc.total_steps // batch)
    fields_ = {
        "method": method,
        "learner": row.learner,
        "features": row.features,
        "n_drones": N,
        "n_features": F,
        "n_actions": 5,
        "config": config.to_dict(),
        "config_hash": config.config_hash(),
        "seed": seed,
        "train_config": tc.to_dict(),
        "torch_version": torch.__version__,
        "torch_threads": TORCH_THREADS,
    }
    net = ActorCritic(envs.single_observation_space.high, N, tc.hidden, seed)
    optimizer = torch.optim.Adam(net.parameters(), lr=tc.learning_rate, eps=1e-5)
    with folder_lock(out):
        manifest, log = ckpt.start_run(out, fields_, resume, force)
        config.save_json(out / "config.json")
        start = 0
        if manifest is None:
            log = ",".join(LOG_COLUMNS) + "\n"
            save = {**fields_, "iterations_done": 0, "agent_steps_done": 0}
            ckpt.save_checkpoint(out, save, net, optimizer, log)
        else:
            ckpt.restore(ckpt.read_tensors(out, manifest), net, optimizer, "--resume")
            start = manifest["iterations_done"]
        ids = torch.arange(N).repeat(B)  # (B*N,) drone id of each row, world-major
        # rollout storage, time-major: (T, B*N, ...); the inputs' one-hot id columns are
        # the same at every step, written once
        x_buf = torch.zeros((T, B * N, F + N))
        x_buf[:, :, F:] = net.inputs(torch.zeros((B * N, F)), ids)[:, F:]
        act_buf = torch.zeros((T, B * N), dtype=torch.int64)
        logp_buf = torch.zeros((T, B * N))
        val_buf = torch.zeros((T, B * N))
        rew_buf = torch.zeros((T, B * N))
        done_buf = torch.zeros((T, B * N))
        t0 = time.perf_counter()
        last_row: tuple = ()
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
                    val_buf[t] = net.critic(x)[:, 0]
                    alive_buf[t] = alive
                    step = envs.step(action.reshape(B, N).numpy())
                    obs = step.obs
                    rew_buf[t] = torch.from_numpy(step.rewards.reshape(-1)).float()
                    done = np.broadcast_to(step.terminated.reshape(B, -1), (B, N))
                    done_buf[t] = torch.from_numpy(done.reshape(-1).astype(np.float32))
                    alive = alive * (1.0 - done_buf[t])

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

            # --- update: the samples of drones still flying
            live = alive_buf.reshape(-1) > 0
            b_x = x_buf.reshape(-1, F + N)[live]
            b_act, b_logp = act_buf.reshape(-1)[live], logp_buf.reshape(-1)[live]
            b_adv, b_ret = adv.reshape(-1)[live], returns.reshape(-1)[live]
            b_val = val_buf.reshape(-1)[live]
            n_samples = len(b_x)
            mb_size = -(-n_samples // tc.num_minibatches)
            order_rng = stream(seed, "deep_minibatch", it)
            stats = []
            for _epoch in range(tc.update_epochs):
                perm = torch.from_numpy(order_rng.permutation(n_samples))
                for lo in range(0, n_samples, mb_size):
                    mb = perm[lo : lo + mb_size]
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
                    value = net.critic(b_x[mb])[:, 0]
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
            last_row = (done_it, done_it * batch, lr, team_return, pg, vl, ent, kl, cf)
            log += _log_row(last_row)
            if on_iteration is not None:
                on_iteration(done_it * batch, iterations * batch, last_row)
            if done_it % tc.checkpoint_every == 0 or done_it == iterations:
                save = {**fields_, "iterations_done": done_it, "agent_steps_done": done_it * batch}
                ckpt.save_checkpoint(out, save, net, optimizer, log)
        wall = time.perf_counter() - t0
    final = {"team_return": last_row[3]} if last_row else {}
    return TrainResult(out, iterations, iterations * batch, start, wall, final)
