"""Files named in requests: opened only under configured folders, read with bounded size.

A path in a skill request comes from anyone on the network. Opened as given it tells the caller
which files exist (the error differs), reads devices until memory runs out (``/dev/zero``), and
fills any cache keyed by the path with ``../`` spellings of one file. ``AllowedFiles`` resolves a
path (symlinks and ``..`` included) and takes it only when the result is a regular file under one
of its folders, or one of its named files; its errors name no path outside them, and read nothing
more than ``max_bytes``, compressed or decompressed (docs/security.md).
"""

from __future__ import annotations

import gzip
import io
import os
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

_OPEN_FLAGS = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
_GZIP_MAGIC = b"\x1f\x8b"


class FileRefused(ValueError):
    """The path names no regular file this service may open (the message says no more than that)."""


class FileTooLarge(ValueError):
    """An allowed file is larger than the limit, as stored or decompressed."""


class FileUnreadable(ValueError):
    """An allowed file could not be read or decompressed."""


@dataclass(frozen=True)
class AllowedFiles:
    """The folders (and single files) whose regular files a service opens on a peer's request."""

    folders: tuple[Path, ...]
    files: tuple[Path, ...]
    max_bytes: int
    what: str = "file"

    @classmethod
    def of(cls, folders: Iterable[Path], files: Iterable[Path | None], *, max_bytes: int,
           what: str = "file") -> AllowedFiles:
        """Resolve the configured folders and files once (a configured symlink is the operator's choice)."""
        return cls(tuple(Path(f).expanduser().resolve() for f in folders),
                   tuple(Path(f).expanduser().resolve() for f in files if f is not None), max_bytes, what)

    def refused(self) -> FileRefused:
        return FileRefused(f"{self.what} names no regular file under the configured folders")

    def resolve(self, requested: str | Path) -> Path:
        """The real path of an allowed file; ``FileRefused`` for anything else, existing or not.

        A relative path is looked up in each folder in turn.
        """
        raw = Path(requested)
        candidates = [raw] if raw.is_absolute() else [folder / raw for folder in self.folders]
        for candidate in candidates:
            try:
                real = candidate.resolve(strict=True)
            except (OSError, RuntimeError, ValueError):  # missing, a symlink loop, a NUL byte
                continue
            if real in self.files or any(real.is_relative_to(folder) for folder in self.folders):
                return real
        raise self.refused()

    def shown(self, real: Path) -> str:
        """How errors name an allowed file: relative to its folder, or the configured file's name."""
        for folder in self.folders:
            if real.is_relative_to(folder):
                return str(real.relative_to(folder))
        return real.name

    def read(self, real: Path, *, decompress: bool = True) -> bytes:
        """Read a path ``resolve`` gave: a regular file (no device, FIFO or swapped-in symlink),
        at most ``max_bytes`` as stored and, gzip-decompressed, as read."""
        try:
            fd = os.open(real, _OPEN_FLAGS)
        except OSError:
            raise self.refused() from None
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):  # a directory, a device, a FIFO (not blocked on: O_NONBLOCK)
            os.close(fd)
            raise self.refused()
        with os.fdopen(fd, "rb") as stream:
            if info.st_size > self.max_bytes:
                raise FileTooLarge(f"{self.what} {self.shown(real)} is {info.st_size} bytes; the limit is "
                                   f"{self.max_bytes}")
            try:
                data = stream.read(self.max_bytes + 1)
            except OSError as exc:
                raise FileUnreadable(f"cannot read {self.what} {self.shown(real)}: {exc.strerror}") from None
        if len(data) > self.max_bytes:  # it grew since the stat
            raise FileTooLarge(f"{self.what} {self.shown(real)} is over the limit of {self.max_bytes} bytes")
        if decompress and data[:2] == _GZIP_MAGIC:
            return self._gunzip(data, real)
        return data

    def _gunzip(self, data: bytes, real: Path) -> bytes:
        """Decompress at most ``max_bytes`` (a gzip bomb stops there)."""
        try:
            with gzip.GzipFile(fileobj=io.BytesIO(data)) as stream:
                out = stream.read(self.max_bytes + 1)
        except (OSError, EOFError) as exc:
            raise FileUnreadable(f"{self.what} {self.shown(real)} is not valid gzip: {exc}") from None
        if len(out) > self.max_bytes:
            raise FileTooLarge(f"{self.what} {self.shown(real)} decompresses to more than {self.max_bytes} bytes")
        return out


def read_bounded(path: Path, max_bytes: int, what: str = "file") -> bytes:
    """Read a file a local user named (a CLI argument), with the same size and decompression bounds."""
    path = Path(path)
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError) as exc:
        raise FileUnreadable(f"cannot read {what} {path}: {getattr(exc, 'strerror', None) or exc}") from None
    allowed = AllowedFiles((), (real,), max_bytes, what)
    try:
        return allowed.read(real)
    except FileRefused:
        raise FileUnreadable(f"{what} {path} is not a regular file") from None
