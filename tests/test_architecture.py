"""The layout's rules, checked on the source: services talk through shared/contracts, never through
each other's packages; the repository's docs stand alone."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SERVICES = sorted(p.name for p in (REPO / "services").iterdir() if (p / "__init__.py").exists())


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.append(node.module)
        elif isinstance(node, ast.Import):
            found.extend(alias.name for alias in node.names)
    return found


def test_no_service_imports_another_services_package() -> None:
    crossings = []
    for service in SERVICES:
        for path in (REPO / "services" / service).rglob("*.py"):
            for module in _imports(path):
                m = re.match(r"agentvln\.services\.(\w+)", module)
                if m and m.group(1) != service:
                    crossings.append(f"{path.relative_to(REPO)} imports {module}")
    assert not crossings, "\n".join(crossings)
    assert len(SERVICES) >= 6  # the walk saw the services


def test_shared_imports_no_service() -> None:
    crossings = [f"{path.relative_to(REPO)} imports {module}" for path in (REPO / "shared").rglob("*.py")
                 for module in _imports(path) if module.startswith("agentvln.services")]
    assert not crossings, "\n".join(crossings)


def test_docs_and_code_never_cite_files_outside_the_repository() -> None:
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                            capture_output=True, text=True, check=True).stdout.split()
    cited = []
    for name in listed:
        path = REPO / name
        if path.suffix not in (".py", ".md") or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        for m in re.finditer(r"\.\./shared/|\bDESIGN\.md\b|\bagentvln-official\.md\b", text):
            cited.append(f"{path.relative_to(REPO)}: {m.group(0)}")
    assert not cited, "\n".join(cited)
