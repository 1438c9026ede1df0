"""Reading the text-map file of a config: its absolute path, the sha256 of its bytes and the
parsed :class:`~stigmarl.sim.maps.World`.

:meth:`stigmarl.config.EnvConfig.from_map_file` calls :func:`read_map_file` (imported
there, so :mod:`stigmarl.config` does not import :mod:`stigmarl.sim.maps`) and the config
keeps the :class:`MapFile` it returns; building an ``EnvConfig`` reads no file. The parsing
itself is :func:`stigmarl.sim.maps.parse_map_text`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from stigmarl.errors import ConfigError
from stigmarl.sim.maps import World, parse_map_text

__all__ = ["MapFile", "read_map_file"]


@dataclass(frozen=True)
class MapFile:
    """A read and parsed map file.

    Attributes:
        path: the absolute path (``~`` expanded), so a config means the same from any folder
            or worker.
        world: the parsed map.
        sha256: hex sha256 of the file's bytes (the config hash counts the map by its content).
    """

    path: str
    world: World
    sha256: str


def read_map_file(map_file: str) -> MapFile:
    """Read and parse ``map_file`` (read once: the hash and the world come from the same bytes).

    Raises :class:`~stigmarl.errors.ConfigError` (key ``map_file``) when the file cannot be read
    or decoded as UTF-8, or is not a valid map.
    """
    path = Path(map_file).expanduser().resolve()
    try:
        data = path.read_bytes()
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"map_file: cannot read {map_file}: {exc}") from None
    world = parse_map_text(text, source=str(path))
    return MapFile(path=str(path), world=world, sha256=hashlib.sha256(data).hexdigest())
