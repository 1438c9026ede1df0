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

__all__ = ["MAX_MAP_BYTES", "MapFile", "read_map_file"]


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


MAX_MAP_BYTES = 64_000_000
"""Largest map file read: the largest grid (``stigmarl.config.MAX_CELLS`` cells) with room
for line ends and trailing blanks."""


def read_map_file(map_file: str) -> MapFile:
    """Read and parse ``map_file`` (read once: the hash and the world come from the same bytes).

    Raises :class:`~stigmarl.errors.ConfigError` (key ``map_file``) when the file cannot be read,
    is not a text map file (not a regular file, too large, not UTF-8, NUL bytes) or is not a
    valid map. A message quotes the path and the problem, never the file's bytes.
    """
    if "\0" in str(map_file):  # (no file has such a name; Path would raise its own error)
        raise ConfigError(f"map_file: {_printable(str(map_file))}: not a file name (a NUL)")
    path = Path(map_file).expanduser().resolve()
    shown = _printable(str(path))
    try:
        if path.exists() and not path.is_file():  # a folder, a pipe or a device: never read
            raise ConfigError(f"map_file: {shown}: not a text map file (not a regular file)")
        size = path.stat().st_size
        if size > MAX_MAP_BYTES:
            raise ConfigError(
                f"map_file: {shown}: not a text map file ({size:,} bytes, "
                f"at most {MAX_MAP_BYTES:,})"
            )
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"map_file: cannot read {shown}: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:  # (its message would quote the file's bytes)
        raise ConfigError(f"map_file: {shown}: not a text map file (not UTF-8 text)") from None
    if "\0" in text:
        raise ConfigError(f"map_file: {shown}: not a text map file (it has NUL bytes)")
    world = parse_map_text(text, source=shown)
    return MapFile(path=str(path), world=world, sha256=hashlib.sha256(data).hexdigest())


def _printable(text: str) -> str:
    """``text`` as it is when printable, else its escaped repr (a message stays one line)."""
    return text if text.isprintable() else repr(text)
