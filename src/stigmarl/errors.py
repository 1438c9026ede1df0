"""The package's shared exception types, in a module that imports nothing of the package.

:class:`ConfigError` lives here so that :mod:`stigmarl.sim.maps` (which raises it for a bad
text map) and :mod:`stigmarl.maploader` need not import :mod:`stigmarl.config`; it is
re-exported from :mod:`stigmarl.config` and :mod:`stigmarl`.
"""

from __future__ import annotations

__all__ = ["ConfigError", "NoLiveEpisode"]


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or impossible.

    The message always starts with the offending key, so the CLI can print it as one line.
    """


class NoLiveEpisode(RuntimeError, ValueError):
    """An env or engine call that needs a live episode (``step``, ``state``, ``render``,
    ``metrics``) made before ``reset()``, or a step after the episode's end.

    A ``RuntimeError`` (the call comes at the wrong time) and a ``ValueError`` (the package's
    bad-input error: the command line prints it as one line).
    """
