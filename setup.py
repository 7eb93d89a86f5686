"""Maps the repository's folders onto the one import root ``agentvln``.

The layout is meant to be read at a glance (``services/<name>/``, ``shared/``), while imports need a
root no other distribution uses; see docs/architecture.md for the table.
"""

from setuptools import find_packages, setup

FOLDER_TO_PACKAGE = {
    "shared": "agentvln.shared",
    "services": "agentvln.services",
    "cli": "agentvln.cli",
    "dataset": "agentvln.dataset",
    "training": "agentvln.training",
    "evaluation": "agentvln.evaluation",
}


def _packages() -> tuple[list[str], dict[str, str]]:
    packages: list[str] = []
    package_dir: dict[str, str] = {}
    for folder, package in FOLDER_TO_PACKAGE.items():
        package_dir[package] = folder
        packages.append(package)
        packages.extend(f"{package}.{sub}" for sub in find_packages(folder))
    return packages, package_dir


PACKAGES, PACKAGE_DIR = _packages()
setup(packages=PACKAGES, package_dir=PACKAGE_DIR)
