"""One plug-in mechanism for everything others may add: brain backends, object detectors, services.

A ``Registry`` maps names to entries of one kind. An entry comes in one of three ways, none of which
edits the code that looks it up:

- it registers itself where it is defined (``@registry.register("name")`` or ``registry.add``), in a
  module of the registry's ``package``, which is imported when a name is first looked up: adding one
  to this repository is one new file;
- an installed distribution names it as an entry point of the registry's ``group``
  (``[project.entry-points."agentvln.backends"] mine = "my_package.module:factory"``);
- a setting names it as ``module:Name`` (or ``path/to/file.py:Name``), imported when resolved.

Entries may also be lazy ``module:Name`` references (``registry.lazy``), so a heavy module is imported
only when its entry is used. ``coerce`` turns what a module holds into the registry's type, or says
why it cannot (a ``TypeError``); every failure is a ``RegistryError`` that names the known entries.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import logging
import pkgutil
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")
F = TypeVar("F")
REFERENCE = re.compile(r"^(?P<module>[A-Za-z_][\w.]*|[^:]+\.py):(?P<name>[A-Za-z_]\w*)$")
"""``module:Name`` or ``path/to/file.py:Name``."""


class RegistryError(LookupError):
    """An unknown name, or a reference that cannot be imported or is not of the registry's kind."""


class _Lazy:
    """An entry not imported yet: where it is (``module:Name``)."""

    def __init__(self, reference: str) -> None:
        self.reference = reference


class Registry(Generic[T]):
    """Named entries of one kind (``kind`` is how messages call them: "backend", "detector", ...)."""

    def __init__(self, kind: str, coerce: Callable[[Any], T], *, group: str | None = None,
                 package: str | None = None, reference: str = "module:Name") -> None:
        self.kind = kind
        self.reference = reference  # how messages write a reference (module:Class, path/file.py:NAME, ...)
        self.group = group  # entry-point group of installed plug-ins
        self.package = package  # its modules are imported before the first lookup: each registers itself
        self._coerce = coerce
        self._entries: dict[str, T | _Lazy] = {}
        self._discovered = package is None and group is None

    def add(self, name: str, entry: T) -> None:
        """Register ``entry`` under ``name``; a name is taken once (the same entry again is a no-op)."""
        self._put(name, entry)

    def lazy(self, name: str, reference: str) -> None:
        """Register ``module:Name``, imported (and coerced) when ``name`` is first looked up."""
        if not REFERENCE.match(reference):
            raise ValueError(f"{self.kind} {name!r}: {reference!r} is not a module:Name reference")
        self._put(name, _Lazy(reference))

    def _put(self, name: str, entry: T | _Lazy) -> None:
        if not name or ":" in name:
            raise ValueError(f"a {self.kind} name must be non-empty and without ':', got {name!r}")
        held = self._entries.get(name)
        if held is not None and held is not entry:
            raise ValueError(f"{self.kind} {name!r} is registered already")
        self._entries[name] = entry

    def register(self, name: str) -> Callable[[F], F]:
        """Decorator: register what it decorates (coerced) under ``name``; the object itself is returned."""
        def decorate(obj: F) -> F:
            self.add(name, self._coerced(obj, f"{self.kind} {name!r}"))
            return obj
        return decorate

    def remove(self, name: str) -> None:
        """Forget ``name`` (a plug-in unloaded, a test's stand-in)."""
        self._entries.pop(name, None)

    def names(self) -> list[str]:
        """Every known name, in registration order (discovery first)."""
        self._discover()
        return list(self._entries)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self.names()

    def get(self, name: str) -> T:
        """The entry registered under ``name``; references are not accepted (see ``resolve``)."""
        self._discover()
        held = self._entries.get(name)
        if held is None:
            raise RegistryError(f"unknown {self.kind} {name!r}; known: {self.known()}")
        if isinstance(held, _Lazy):
            held = self._entries[name] = self._load(held.reference, f"{self.kind} {name!r}")
        return held

    def resolve(self, spec: str) -> T:
        """A registered name, or a ``module:Name`` / ``path/file.py:Name`` reference imported now."""
        if spec in self.names() or not REFERENCE.match(spec):
            return self.get(spec)
        return self._load(spec, f"{self.kind} {spec!r}")

    def check(self, spec: str) -> str:
        """``spec`` if it is a known name or has the form of a reference (nothing imported), else a RegistryError."""
        if spec in self.names() or REFERENCE.match(spec):
            return spec
        raise RegistryError(f"{self.kind} must be {self.known()}, got {spec!r}")

    def known(self) -> str:
        """The names for a message: ``a, b, c or module:Name``."""
        return ", ".join(self.names()) + f" or {self.reference}"

    def _load(self, reference: str, what: str) -> T:
        try:
            obj = load_reference(reference)
        except RegistryError as exc:
            raise RegistryError(f"{what} cannot be imported: {exc}") from None
        return self._coerced(obj, reference)

    def _coerced(self, obj: Any, what: str) -> T:
        try:
            return self._coerce(obj)
        except TypeError as exc:
            raise RegistryError(f"{what} {exc}") from None

    def _discover(self) -> None:
        """Import the package's modules (each registers itself), then add the installed entry points."""
        if self._discovered:
            return
        self._discovered = True  # first: the modules imported below call ``add``
        if self.package is not None:
            for module in pkgutil.iter_modules(importlib.import_module(self.package).__path__):
                if not module.name.startswith("_"):
                    importlib.import_module(f"{self.package}.{module.name}")
        if self.group is not None:
            for point in importlib.metadata.entry_points(group=self.group):
                if point.name in self._entries:
                    log.warning("%s %r from %s ignored: the name is taken", self.kind, point.name, point.value)
                elif REFERENCE.match(point.value):
                    self._entries[point.name] = _Lazy(point.value)
                else:
                    log.warning("%s %r ignored: %r is not module:Name", self.kind, point.name, point.value)


def load_reference(reference: str) -> Any:
    """What ``module:Name`` or ``path/to/file.py:Name`` names (the file is imported as a module of its own)."""
    m = REFERENCE.match(reference)
    if m is None:
        raise RegistryError(f"{reference!r} is not module:Name or path/file.py:Name")
    module = _import(m.group("module"))
    try:
        return getattr(module, m.group("name"))
    except AttributeError:
        raise RegistryError(f"{m.group('module')} has no {m.group('name')!r}") from None


def _import(module: str) -> Any:
    if module.endswith(".py"):
        path = Path(module)
        if not path.is_file():
            raise RegistryError(f"no such file: {module}")
        spec = importlib.util.spec_from_file_location(f"agentvln_plugin_{path.stem}", path)
        assert spec is not None and spec.loader is not None
        loaded = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = loaded
        spec.loader.exec_module(loaded)
        return loaded
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise RegistryError(f"cannot import {module}: {exc}") from None
