"""How drones share their pheromone maps (SPEC §6), as one validated value.

``Comm(mode="global")`` is one shared map; ``Comm(mode="local", dropout=0.25)`` gives each
drone its own map, max-merged each step over the links within ``comm_radius`` that are up,
each up with probability ``1 - dropout`` (the ``iid`` link model). The mode and the dropout
live here and reach the kernels as the :class:`~stigmarl.sim.params.KernelParams` fields
``local`` and ``link_up``; the other link models are config keys (``link_model`` and its
keys, :data:`stigmarl.config.LINK_KEYS`: a world condition a study can sweep like any key),
packed beside them and checked against the Comm by
:func:`~stigmarl.sim.params.check_comm_keys`. A new link parameter is a config key, a
KernelParams field and the line of :func:`stigmarl.sim.step._link_up` that reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["COMM_MODES", "Comm"]

COMM_MODES = ("global", "local")


@dataclass(frozen=True)
class Comm:
    """A communication setting (SPEC §6).

    Attributes:
        mode: ``global`` (one shared map) or ``local`` (one map per drone, merged over links).
        dropout: probability that a link within ``comm_radius`` is down in a step (local only).
    """

    mode: str = "global"
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in COMM_MODES:
            raise ValueError(f"comm: unknown comm mode {self.mode!r} (choose from global, local)")
        if isinstance(self.dropout, bool) or not isinstance(self.dropout, int | float):
            raise ValueError(f"dropout: must be a number in [0, 1], got {self.dropout!r}")
        if not (math.isfinite(self.dropout) and 0.0 <= float(self.dropout) <= 1.0):
            raise ValueError(f"dropout: must be in [0, 1], got {self.dropout}")
        if self.mode == "global" and self.dropout != 0.0:
            raise ValueError("dropout: link dropout needs comm='local' (global comm has no links)")
        object.__setattr__(self, "dropout", float(self.dropout))

    @classmethod
    def of(cls, comm: Comm | str, dropout: float | None = None) -> Comm:
        """``comm`` as a :class:`Comm`: a Comm as it is (``dropout`` must then be None or
        agree), or a mode name with ``dropout`` (default 0)."""
        if isinstance(comm, Comm):
            if dropout is not None and float(dropout) != comm.dropout:
                raise ValueError(f"dropout: {dropout} given beside {comm!r}")
            return comm
        if not isinstance(comm, str):
            raise ValueError(f"comm: expected 'global', 'local' or a Comm, got {comm!r}")
        return cls(comm, 0.0 if dropout is None else dropout)

    @property
    def local(self) -> bool:
        """One map per drone (``mode == "local"``)."""
        return self.mode == "local"

    def as_dict(self) -> dict[str, Any]:
        """The value as plain fields (for JSON and CSV)."""
        return {"comm": self.mode, "dropout": self.dropout}

    def __str__(self) -> str:
        return self.mode if not self.local else f"local (dropout {self.dropout:g})"
