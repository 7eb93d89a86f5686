"""The one plug-in mechanism: names, module:Name references, lazy entries, package discovery, entry points."""

from __future__ import annotations

import importlib.metadata
import sys
from pathlib import Path
from typing import Any

import pytest

from agentvln.shared.registry import Registry, RegistryError

MARKER = "a module attribute a reference can name"


def _text(obj: Any) -> str:
    if not isinstance(obj, str):
        raise TypeError("is not a string")
    return obj


def test_an_unknown_name_is_an_error_that_lists_the_known_ones() -> None:
    things = Registry("thing", _text)
    things.add("one", "1")

    with pytest.raises(RegistryError, match="thing 'two' is not a string"):  # refused at registration, not at use
        things.register("two")(lambda: None)
    with pytest.raises(RegistryError, match=r"unknown thing 'three'; known: one or module:Name"):
        things.get("three")


def test_register_returns_what_it_decorates_and_a_name_is_taken_once() -> None:
    things = Registry("thing", lambda obj: obj)

    @things.register("f")
    def f() -> int:
        return 1

    assert f() == 1 and things.get("f") is f and "f" in things and things.names() == ["f"]
    things.add("f", f)  # the same entry again: a module imported twice
    with pytest.raises(ValueError, match="registered already"):
        things.add("f", lambda: 2)
    with pytest.raises(ValueError, match="without ':'"):
        things.add("a:b", f)
    things.remove("f")
    assert "f" not in things


def test_module_and_file_references_resolve(tmp_path: Path) -> None:
    things = Registry("thing", _text)
    assert things.resolve(f"{__name__}:MARKER") == MARKER
    plugin = tmp_path / "my_plugin.py"
    plugin.write_text('VALUE = "from a file"\n')
    assert things.resolve(f"{plugin}:VALUE") == "from a file"


@pytest.mark.parametrize(("spec", "match"), [
    ("no_such_module_anywhere:Thing", r"thing 'no_such_module_anywhere:Thing' cannot be imported: cannot import "
                                      r"no_such_module_anywhere"),
    (f"{__name__}:NO_SUCH_NAME", r"cannot be imported: tests\.shared\.test_registry has no 'NO_SUCH_NAME'"),
    (f"{__name__}:_text", r"tests\.shared\.test_registry:_text is not a string"),
    ("missing_file.py:VALUE", "no such file: missing_file.py"),
    ("not a reference", "unknown thing 'not a reference'"),
])
def test_a_bad_reference_is_a_clear_error(spec: str, match: str) -> None:
    with pytest.raises(RegistryError, match=match):
        Registry("thing", _text).resolve(spec)


def test_check_accepts_names_and_the_form_of_a_reference_without_importing() -> None:
    things = Registry("detector", _text, reference="module:Class")
    things.add("none", "-")
    assert things.check("none") == "none"
    assert things.check("not_imported_yet.module:Class") == "not_imported_yet.module:Class"
    assert "not_imported_yet" not in sys.modules
    with pytest.raises(RegistryError, match="detector must be none or module:Class, got 'grounding dino'"):
        things.check("grounding dino")


def test_a_lazy_entry_is_imported_when_first_looked_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "heavy_plugin_module.py").write_text('ENTRY = "loaded"\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    things = Registry("thing", _text)
    things.lazy("heavy", "heavy_plugin_module:ENTRY")
    assert things.names() == ["heavy"] and "heavy_plugin_module" not in sys.modules
    assert things.get("heavy") == "loaded" and "heavy_plugin_module" in sys.modules
    with pytest.raises(ValueError, match="not a module:Name reference"):
        things.lazy("bad", "no colon here")


def test_the_modules_of_a_package_register_themselves(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Adding an entry to the package is one new file: nothing lists the modules."""
    package = tmp_path / "plugs_for_test"
    package.mkdir()
    (package / "__init__.py").write_text(
        "from agentvln.shared.registry import Registry\n"
        "things = Registry('thing', str, package='plugs_for_test')\n")
    (package / "alpha.py").write_text("from plugs_for_test import things\nthings.add('alpha', 'A')\n")
    (package / "beta.py").write_text("from plugs_for_test import things\n\n\n@things.register('beta')\nclass Beta: ...\n")
    (package / "_private.py").write_text("raise AssertionError('private modules are not imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from plugs_for_test import things  # type: ignore[import-not-found]

    assert things.names() == ["alpha", "beta"]
    assert things.get("alpha") == "A" and things.get("beta").startswith("<class")


def test_installed_entry_points_add_entries_but_never_replace_one(monkeypatch: pytest.MonkeyPatch) -> None:
    points = [importlib.metadata.EntryPoint(name="installed", value=f"{__name__}:MARKER", group="agentvln.things"),
              importlib.metadata.EntryPoint(name="builtin", value=f"{__name__}:MARKER", group="agentvln.things")]
    asked: list[str] = []

    def entry_points(*, group: str) -> list[importlib.metadata.EntryPoint]:
        asked.append(group)
        return points

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    things = Registry("thing", _text, group="agentvln.things")
    things.add("builtin", "mine")
    assert things.get("installed") == MARKER and things.get("builtin") == "mine" and asked == ["agentvln.things"]


def test_the_cli_services_are_registry_entries() -> None:
    from agentvln.cli.serve import load_service, services

    assert services.names() == ["sim", "perception", "planner", "brain", "robot", "replay"]
    with pytest.raises(RegistryError, match="unknown service 'warp-drive'; known: sim, perception, .* or path/file.py:NAME"):
        load_service("warp-drive")
