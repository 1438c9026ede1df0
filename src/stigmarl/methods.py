"""The method registry: every method named once, with everything the package needs of it.

A row (:class:`Method`) gives a method's kind (``rule``, ``learned`` for tabular Q, or
``deep`` for a torch learner), its compiled decision kernel and after-step hook
(:mod:`stigmarl.policies.memory` signatures), its label and colour for tables and figures,
the random streams it draws, what it observes, and how its
:class:`~stigmarl.policies.memory.Memory` is sized. Evaluation, training, the Python policy
objects, the command line, ``reproduce``'s protocol, the tables, figures and the report all
read this table; a method registered with :func:`register_method` (from any module, see
``examples/custom_method.py``) works everywhere a built-in one does.

A ``deep`` row has no kernels: it names its learner module (``learner``, e.g.
``stigmarl.deep.ippo``, ``stigmarl.deep.mappo``, ``stigmarl.deep.iql``, ``stigmarl.deep.qmix``
or ``stigmarl.deep.vdn``, see :mod:`stigmarl.deep`), imported only when the method is trained
or evaluated, so the registry (and the core package) never imports torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from stigmarl.config import METHOD_OPTIONS
from stigmarl.policies.kernels import (
    frontier_after,
    frontier_decide,
    label_components,
    no_after,
    q_after,
    q_decide,
    random_decide,
    stigmergy_decide,
)
from stigmarl.policies.memory import (
    AFTER_SIGNATURE,
    DECIDE_SIGNATURE,
    Memory,
    compiled,
    new_memory,
)
from stigmarl.sim.maps import World
from stigmarl.sim.params import FEATURE_SETS, KNOW_SHARED, KernelParams

__all__ = [
    "KINDS",
    "Method",
    "check_q_tables",
    "compile_kernels",
    "deep_methods",
    "get_method",
    "learned_methods",
    "method_names",
    "register_method",
    "rule_methods",
]

KINDS = ("rule", "learned", "deep")

MemoryFn = Callable[[KernelParams, World, np.ndarray], Memory]


def rule_memory(p: KernelParams, world: World, rng: np.ndarray) -> Memory:
    """The memory of a method that keeps nothing but its policy stream (and, for the random
    walk, its number of actions from ``random_hover``: read from the memory, so that a
    decision reads no parameter)."""
    return new_memory(world.starts.shape[0], rng, moves=p.random_moves)


def frontier_memory(p: KernelParams, world: World, rng: np.ndarray) -> Memory:
    """``frontier``: component labels, the known-covered records (one shared, the ground
    truth, with ``frontier_knowledge = "shared"`` in global comm; else one per drone) and the
    BFS work space."""
    kinds = np.ascontiguousarray(world.kinds)
    h, w = kinds.shape
    n = world.starts.shape[0]
    own = p.local or p.frontier_knowledge != KNOW_SHARED
    known = np.zeros((n if own else 1, h, w), dtype=np.bool_)
    return new_memory(
        n,
        rng,
        known=known,
        known_prev=np.zeros_like(known),
        labels=label_components(kinds),
        work=np.zeros((3, h * w), dtype=np.int64),
    )


@dataclass(frozen=True)
class Method:
    """One registry row.

    Attributes:
        name: the method's name in every command, file and column (``method``).
        kind: ``rule`` (runs as it is), ``learned`` (tabular Q, needs trained Q-tables) or
            ``deep`` (a torch learner, needs a trained network; no kernels).
        decide: compiled ``decide(ctx, actions)`` (:func:`~stigmarl.policies.memory.
            decision_kernel`); None for a deep method.
        after: compiled ``after(ctx, actions, t)`` (:func:`~stigmarl.policies.memory.
            hook_kernel`), after the reset and every step; None if the method has none.
        label: display name in tables, figures and the report.
        colour: matplotlib colour of its lines in figures.
        streams: the named random streams its kernels draw from (``policy``; learned methods
            also ``exploration`` while training), as :func:`stigmarl.seeding.stream` names.
        features: the feature set a learned method observes (its Table 3 states; a deep
            method's vector observations); None for a rule-based method.
        observes: its decisions read the observations (features / Table 3 states), so the
            whole-episode path must compute them.
        memory: ``memory(p, world, rng) -> Memory`` sizes its memory at the start of an
            episode (``rng``: the ``(4,) uint64`` policy stream state).
        tracks_steps: its memory advances once per step (the hook does work), so a Python
            policy object must be called exactly once per env step.
        options: the method options (:data:`stigmarl.config.METHOD_OPTIONS`) its kernels
            read, through :class:`~stigmarl.sim.params.KernelParams`; its evaluation job keys
            hash these and no other option.
        description: one line for ``--help`` and the README.
        learner: a deep method's learner module (dotted name, imported lazily by
            :meth:`learner_module`; the interface is in :mod:`stigmarl.deep`).
    """

    name: str
    kind: str
    decide: Callable | None
    label: str
    colour: str
    after: Callable | None = None
    streams: tuple[str, ...] = ("policy",)
    features: str | None = None
    observes: bool = False
    memory: MemoryFn = rule_memory
    tracks_steps: bool = False
    options: tuple[str, ...] = ()
    description: str = ""
    learner: str | None = None

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"method: name must be letters, digits, '_' or '-', got {self.name!r}")
        if self.kind not in KINDS:
            raise ValueError(
                f"method {self.name}: kind must be 'rule', 'learned' or 'deep', got {self.kind!r}"
            )
        if (self.kind == "deep") != (self.learner is not None):
            raise ValueError(f"method {self.name}: a deep method, and only one, names a learner")
        if self.kind in ("learned", "deep"):
            if self.features not in FEATURE_SETS:
                raise ValueError(
                    f"method {self.name}: a learned method needs a feature set "
                    f"(one of {', '.join(FEATURE_SETS)})"
                )
        elif self.features is not None:
            raise ValueError(f"method {self.name}: a rule-based method has no feature set")
        bad = [o for o in self.options if o not in METHOD_OPTIONS]
        if bad or isinstance(self.options, str):
            raise ValueError(
                f"method {self.name}: options must be a tuple of method options "
                f"({', '.join(METHOD_OPTIONS)}), got {self.options!r}"
            )
        if self.kind == "deep":
            if self.decide is not None or self.after is not None:
                raise ValueError(f"method {self.name}: a deep method has no kernels")
            return
        for hook in ("decide", "after"):
            fn = getattr(self, hook)
            if fn is None and hook == "after":
                continue
            if not hasattr(fn, "signatures"):
                raise ValueError(
                    f"method {self.name}: {hook} must be a compiled kernel "
                    f"(decision_kernel / hook_kernel)"
                )

    @property
    def kernels(self) -> tuple[Callable, Callable]:
        """``(decide, after)`` as the compiled episode loop takes them: a method without a
        hook gets the one that does nothing (``no_after``). Not for a deep method."""
        return self.decide, no_after if self.after is None else self.after

    @property
    def learned(self) -> bool:
        """Whether the method is tabular Q (needs trained Q-tables)."""
        return self.kind == "learned"

    @property
    def deep(self) -> bool:
        """Whether the method is a deep learner (needs a trained network)."""
        return self.kind == "deep"

    @property
    def trained(self) -> bool:
        """Whether the method needs a trained model (tabular or deep)."""
        return self.kind != "rule"

    def learner_module(self) -> ModuleType:
        """A deep method's learner module (imports torch; a one-line ``ValueError`` when the
        ``deep`` extra is missing)."""
        if self.learner is None:
            raise ValueError(f"method {self.name}: not a deep method")
        from stigmarl.deep import import_torch

        import_torch()
        return importlib.import_module(self.learner)


def check_q_tables(method: Method, q: np.ndarray | None, n_drones: int, n_states: int) -> None:
    """Raise ``ValueError`` unless ``q`` is a float array of Q-tables of shape ``(1 or
    n_drones, n_states, 5)`` for the learned ``method`` (the one check of a method's tables,
    made by :func:`~stigmarl.rollout.run_episode` and by the policy objects)."""
    shape = None if q is None else np.shape(q)
    want = (n_states, 5)
    if shape is None or len(shape) != 3 or shape[0] not in (1, n_drones) or shape[1:] != want:
        raise ValueError(
            f"q: method {method.name!r} needs Q-tables of shape (1 or {n_drones}, {n_states}, "
            f"5), got {shape}"
        )
    if not np.issubdtype(np.asarray(q).dtype, np.floating):
        raise ValueError(f"q: Q-tables must hold floats, got dtype {np.asarray(q).dtype}")


_REGISTRY: dict[str, Method] = {}


def register_method(method: Method, *, replace: bool = False) -> Method:
    """Add ``method`` to the registry (``replace=True`` to redefine a name) and return it."""
    if not isinstance(method, Method):
        raise ValueError(f"method: expected a Method, got {type(method).__name__}")
    if method.name in _REGISTRY and not replace:
        raise ValueError(f"method: {method.name!r} is already registered")
    _REGISTRY[method.name] = method
    return method


def get_method(name: str | Method) -> Method:
    """The registry row of ``name`` (a Method is returned as it is)."""
    if isinstance(name, Method):
        return name
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"method: unknown method {name!r} (choose from {', '.join(_REGISTRY)})"
        ) from None


def method_names() -> tuple[str, ...]:
    """Every registered method, in registration order (the order of tables and figures)."""
    return tuple(_REGISTRY)


def rule_methods() -> tuple[str, ...]:
    """The registered rule-based methods."""
    return tuple(m.name for m in _REGISTRY.values() if not m.trained)


def learned_methods() -> tuple[str, ...]:
    """The registered learned (tabular Q) methods."""
    return tuple(m.name for m in _REGISTRY.values() if m.learned)


def deep_methods() -> tuple[str, ...]:
    """The registered deep methods (torch learners)."""
    return tuple(m.name for m in _REGISTRY.values() if m.deep)


def compile_kernels(names: Iterable[str] | None = None) -> None:
    """Compile (or load from the disk cache) the kernels of the methods ``names`` (default:
    every registered one; a deep method has none), which are otherwise compiled at their
    first use (:func:`~stigmarl.policies.memory.compiled`), with the hook the episode loop
    gives a method without one: a process that forks workers to run these methods does this
    first, so that every worker starts with them loaded."""
    for name in _REGISTRY if names is None else names:
        m = get_method(name)
        if not m.deep:
            decide, after = m.kernels
            compiled(decide, DECIDE_SIGNATURE)
            compiled(after, AFTER_SIGNATURE)


def _q_method(name: str, label: str, colour: str, description: str) -> Method:
    return Method(
        name=name,
        kind="learned",
        decide=q_decide,
        after=q_after,
        label=label,
        colour=colour,
        streams=("policy", "exploration"),
        features=name,
        observes=True,
        options=("eval_epsilon",),
        description=description,
    )


for _m in (
    Method(
        "random",
        "rule",
        random_decide,
        "Random walk",
        "#7f7f7f",
        options=("random_hover",),
        description="uniform over the five actions (the four moves without random_hover)",
    ),
    Method(
        "frontier",
        "rule",
        frontier_decide,
        "Frontier search",
        "#ff7f0e",
        after=frontier_after,
        memory=frontier_memory,
        tracks_steps=True,
        options=("frontier_knowledge",),
        description="BFS step towards the nearest cell not known as covered",
    ),
    Method(
        "stigmergy",
        "rule",
        stigmergy_decide,
        "Stigmergy only",
        "#2ca02c",
        description="best-scoring move on the pheromone map",
    ),
    _q_method("hybrid", "Hybrid", "#1f77b4", "tabular Q with directional gradients"),
    _q_method("rl_only", "RL-only", "#d62728", "tabular Q on the pheromone values only"),
    _q_method(
        "no_gradient", "No directional gradients", "#9467bd", "hybrid without the cone gradients"
    ),
    _q_method(
        "no_density", "No neighbour density", "#8c564b", "hybrid without the neighbour density"
    ),
):
    register_method(_m)
register_method(
    Method(
        "ippo",
        "deep",
        None,
        "IPPO",
        "#17becf",
        streams=("policy", "deep_init", "deep_env", "deep_policy", "deep_minibatch"),
        features="hybrid",
        observes=True,
        learner="stigmarl.deep.ippo",
        description="independent PPO, one actor-critic shared by the drones (stigmarl[deep])",
    )
)
register_method(
    Method(
        "mappo",
        "deep",
        None,
        "MAPPO",
        "#bcbd22",
        streams=("policy", "deep_init", "deep_env", "deep_policy", "deep_minibatch"),
        features="hybrid",
        observes=True,
        learner="stigmarl.deep.mappo",
        description="PPO with a shared actor and a critic on the global state (stigmarl[deep])",
    )
)
register_method(
    Method(
        "iql",
        "deep",
        None,
        "IQL",
        "#e377c2",
        streams=("policy", "deep_init", "deep_env", "deep_policy", "deep_minibatch"),
        features="hybrid",
        observes=True,
        learner="stigmarl.deep.iql",
        description="independent double DQN, one Q-network shared by the drones (stigmarl[deep])",
    )
)
for _name, _label, _colour, _about in (
    ("qmix", "QMIX", "#98df8a", "QMIX, a shared Q-network and a monotonic mixer on the state"),
    ("vdn", "VDN", "#ffbb78", "VDN, a shared Q-network trained on the sum of the drones' values"),
):
    register_method(
        Method(
            _name,
            "deep",
            None,
            _label,
            _colour,
            streams=("policy", "deep_init", "deep_env", "deep_policy", "deep_minibatch"),
            features="hybrid",
            observes=True,
            learner=f"stigmarl.deep.{_name}",
            description=f"{_about} (stigmarl[deep])",
        )
    )
# the deep version of the paper's ablation: MAPPO on other observations (issue 13, item 5)
for _name, _features, _label, _colour, _about in (
    ("mappo_rl_only", "rl_only", "MAPPO, RL-only", "#ff9896", "on the pheromone values only"),
    ("mappo_patch", "patch", "MAPPO, patch", "#aec7e8", "on the raw window, a conv net a head"),
):
    register_method(
        Method(
            _name,
            "deep",
            None,
            _label,
            _colour,
            streams=("policy", "deep_init", "deep_env", "deep_policy", "deep_minibatch"),
            features=_features,
            observes=True,
            learner="stigmarl.deep.mappo",
            description=f"MAPPO {_about} (stigmarl[deep])",
        )
    )
