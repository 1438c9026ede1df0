"""A trained deep policy on the simulator: evaluation episodes and the PettingZoo policy object.

The policy samples each drone's action from its network's action probabilities by inverse
CDF on one uniform per drone per step (:func:`sample_actions`). In an evaluation run the
uniforms are ``n_drones`` draws a step from the run's ``policy`` stream
(:func:`stigmarl.evaluation.run_streams`), and the map, link and fault draws are the run's
too, so a deep method's ``episodes.csv`` rows are paired with every other method's, and one
run's result does not depend on which other runs are evaluated. Sampling, not the arg-max,
is the policy PPO trained: with local observations that alias many cells, a deterministic
policy can loop forever where the stochastic one moves on. A greedy policy (IQL's) gives the
one-hot of its action, which the draw returns whatever the uniform (``u < 1``): it still
draws the same uniforms, so the streams stay paired.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from stigmarl.config import EnvConfig
from stigmarl.deep import import_torch
from stigmarl.sim.comm import Comm
from stigmarl.sim.episode import EpisodeResult
from stigmarl.sim.maps import World

if TYPE_CHECKING:
    import torch

    from stigmarl.deep.checkpoints import DeepModel
    from stigmarl.env import StigmergyEnv

__all__ = ["DeepPolicy", "run_episode", "sample_actions"]


def sample_actions(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``(M,) int64`` actions drawn from ``probs (M, 5)`` by inverse CDF on ``u (M,)``
    uniforms in ``[0, 1)``: the first action whose cumulative probability exceeds ``u``."""
    cdf = probs.double().cumsum(-1)
    return (cdf <= u.double()[:, None]).sum(-1).clamp(max=probs.shape[-1] - 1)


def run_episode(
    model: DeepModel,
    config: EnvConfig,
    world: World,
    *,
    policy_rng: np.random.Generator,
    comm_rng: np.random.Generator,
    fault_rngs: tuple[np.random.Generator, ...],
    comm: Comm,
) -> EpisodeResult:
    """One evaluation episode of ``model`` on ``world`` (``max_steps`` steps of the
    :class:`~stigmarl.sim.engine.Engine`, the drones' actions sampled from the policy with
    ``policy_rng``); its metrics and coverage curve, as :func:`stigmarl.rollout.run_episode`."""
    from stigmarl.sim.engine import Engine

    torch = import_torch()
    engine = Engine(config, model.manifest["features"], comm)
    engine.reset(world, comm_rng, fault_rngs)
    n = config.n_drones
    ids = torch.arange(n)
    net = model.network
    with torch.no_grad():
        for _ in range(config.max_steps):
            probs = net.action_probs(torch.from_numpy(engine.obs), ids)
            u = torch.from_numpy(policy_rng.random(n))
            engine.step(sample_actions(probs, u).numpy())
    m = engine.metrics()
    curve = m.pop("coverage_curve")
    return EpisodeResult(metrics=m, coverage_curve=curve)


class DeepPolicy:
    """A deep model driving every drone of a :class:`~stigmarl.env.StigmergyEnv` (as
    :class:`stigmarl.policies.Policy`): call :meth:`act` once after ``reset()`` and once
    after each ``step()``; it draws ``n_drones`` uniforms from ``rng`` per call, so on the
    run's streams it replays :func:`run_episode` exactly."""

    def __init__(self, model: DeepModel, env: StigmergyEnv, rng: np.random.Generator) -> None:
        if env.features != model.manifest["features"]:
            raise ValueError(
                f"features: the model observes {model.manifest['features']!r}, "
                f"the env {env.features!r}"
            )
        self.model = model
        self.env = env
        self.rng = rng
        self._torch = import_torch()
        self._agents = list(env.possible_agents)
        self._ids = self._torch.arange(len(self._agents))

    def act(self, observations: dict[str, Any], infos: dict[str, Any]) -> dict[str, int]:
        """The actions of every live agent, keyed like ``env.agents`` (empty once over)."""
        if not self.env.agents:
            return {}
        torch = self._torch
        with torch.no_grad():
            obs = torch.from_numpy(self.env.engine.obs)
            probs = self.model.network.action_probs(obs, self._ids)
        u = torch.from_numpy(self.rng.random(len(self._agents)))
        acts = sample_actions(probs, u).tolist()
        index = {a: i for i, a in enumerate(self._agents)}
        return {a: acts[index[a]] for a in self.env.agents}
