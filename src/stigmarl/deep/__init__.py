"""Deep multi-agent learners on the CPU with torch (issue 13): ``stigmarl[deep]``.

One readable module per algorithm, each a method of the registry (:mod:`stigmarl.methods`,
kind ``deep``, its ``learner`` naming the module): :mod:`~stigmarl.deep.ippo` and
:mod:`~stigmarl.deep.mappo`, on the PPO loop they share (:mod:`stigmarl.deep.ppo`), and
:mod:`~stigmarl.deep.iql` (a double DQN, its own loop on the same run pieces) with its
value-factorisation siblings :mod:`~stigmarl.deep.qmix` and :mod:`~stigmarl.deep.vdn` (one
loop, :func:`stigmarl.deep.qmix.train_factorised`). A learner module provides:

- ``Config``: its frozen hyper-parameter dataclass (a docstring per field, defaults cited),
  with ``keys()``, ``to_dict()`` and a validating ``__post_init__``;
- ``train(method, seed, config, train_config, out, *, resume, force, on_iteration)``: the
  training loop, checkpointing into ``out`` (:mod:`stigmarl.deep.checkpoints`);
- ``build_network(manifest)``: the network a checkpoint's manifest describes, with freshly
  initialised weights, whose ``action_probs(obs, drone_ids)`` gives the policy (IQL's: the
  one-hot of its greedy action, as QMIX's and VDN's);
- optionally ``check_fits(method, env_config, config)``: a one-line ``ConfigError`` when a run
  would break the learner's memory limits (every built-in learner has one), which its
  training loop raises too; ``train`` (which lowers a memory-bound default that does not
  fit, ``num_envs`` or ``buffer_size``, saying so), ``reproduce`` and studies call it
  before they plan any job.

Loading, verifying and running a trained model is shared (:func:`load_model`,
:class:`~stigmarl.deep.checkpoints.DeepModel`, :mod:`stigmarl.deep.rollout`). Nothing here
imports torch at import time; :func:`import_torch` does, once a deep method is used, and
fixes its thread count.
"""

from __future__ import annotations

from types import ModuleType

__all__ = ["TORCH_THREADS", "import_torch"]

TORCH_THREADS = 1
"""torch's intra-op thread count, fixed in code: on the CPU a rerun gives the same bits
only with the same count (1 and 2 threads differ). One thread measured faster than two for
these small networks on the 2-core machines (``benchmarks/bench_ippo.py``), and leaves the
other core to a second worker."""


def import_torch() -> ModuleType:
    """``torch``, with its thread count fixed (:data:`TORCH_THREADS`); a ``ValueError`` of one
    line when the ``deep`` extra is not installed."""
    try:
        import torch
    except ImportError:
        raise ValueError(
            "method: deep learners need torch: pip install torch==2.13.0 safetensors "
            "(or pip install 'stigmarl[deep]', torch first)"
        ) from None
    if torch.get_num_threads() != TORCH_THREADS:
        torch.set_num_threads(TORCH_THREADS)
    return torch


def load_model(folder):  # noqa: ANN001, ANN201 - re-exported, typed there
    """Load and verify a deep model folder (:func:`stigmarl.deep.checkpoints.load_model`)."""
    from stigmarl.deep.checkpoints import load_model as load

    return load(folder)
