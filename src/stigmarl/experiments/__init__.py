"""The paper protocol (SPEC §10) as a grid of small, cached, resumable jobs."""

from stigmarl.experiments.protocol import PROTOCOLS, Protocol, resolve_protocol
from stigmarl.experiments.runner import ReproduceResult, RunOptions, reproduce

__all__ = [
    "PROTOCOLS",
    "Protocol",
    "ReproduceResult",
    "RunOptions",
    "reproduce",
    "resolve_protocol",
]
