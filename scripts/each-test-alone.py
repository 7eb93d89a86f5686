"""Run every test file (or every test) in a pytest process of its own: none may need another to run first.

    .venv/bin/python scripts/each-test-alone.py            # each file alone (about the suite's own time)
    .venv/bin/python scripts/each-test-alone.py --tests tests/brain tests/shared   # each test alone

The suite's own run shuffles the order (pytest-randomly); this catches the other half of a hidden
dependency: a test that passes only because an earlier one in its module, or a module-scoped
fixture another test warmed, left something behind. Exit status 1 when any item failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def collect(paths: list[str], per_test: bool) -> list[str]:
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:randomly", *paths],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout
    ids = [line for line in out.splitlines() if "::" in line]
    return ids if per_test else sorted({i.split("::")[0] for i in ids})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("paths", nargs="*", default=["tests"])
    parser.add_argument("--tests", action="store_true", help="each test alone, not each file")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per item")
    args = parser.parse_args()
    items = collect(args.paths, args.tests)
    failed: list[str] = []
    started = time.monotonic()
    for n, item in enumerate(items, 1):
        t0 = time.monotonic()
        try:
            done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:randomly", item], cwd=REPO,
                                  capture_output=True, text=True, timeout=args.timeout)
            ok, tail = done.returncode == 0, done.stdout.strip().splitlines()[-1:] or [""]
        except subprocess.TimeoutExpired:
            ok, tail = False, [f"timed out after {args.timeout:.0f} s"]
        if not ok:
            failed.append(item)
        print(f"[{n}/{len(items)}] {'ok  ' if ok else 'FAIL'} {item} ({time.monotonic() - t0:.0f} s) {tail[0]}",
              flush=True)
    print(f"{len(items) - len(failed)} of {len(items)} passed alone in {time.monotonic() - started:.0f} s")
    for item in failed:
        print(f"FAILED alone: {item}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
