"""`agentvln eval` end to end: it starts the services, runs episodes, writes results; resumes; compares."""

from __future__ import annotations

import csv
import gzip
import json
from pathlib import Path

import pytest

from agentvln.services.sim.episodes import generate_split, save_episodes
from tests.support import run_cli


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two real episodes and one whose scene does not exist."""
    path = tmp_path_factory.mktemp("eval") / "episodes.json.gz"
    eps = [e for _, es in generate_split("val_unseen", 1, 2) for e in es]
    broken = eps[0].model_copy(update={"episode_id": 99, "scene_id": "apt9-123456"})
    save_episodes(path, [*eps, broken])
    return path


@pytest.fixture(scope="module")
def oracle_run(episodes: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("eval") / "oracle"
    done = run_cli("eval", "--episodes", str(episodes), "--brain", "oracle", "--out", str(out), "--plots", "1",
                   timeout=300)
    assert done.returncode == 0, done.stderr
    return out, done.stdout


def test_results_csv_summary_and_plots(oracle_run: tuple[Path, str]) -> None:
    out, stdout = oracle_run
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["brain"] == "oracle" and "eclipse-zenoh" in results["versions"]
    by_id = {e["episode_id"]: e for e in results["episodes"]}
    assert set(by_id) == {"0", "1", "99"}
    assert by_id["99"]["outcome"].startswith("reset failed") and by_id["99"]["metrics"] is None
    good = [by_id["0"], by_id["1"]]
    assert all(e["outcome"] == "stop" and e["metrics"]["sr"] == 1.0 for e in good), good
    assert all(e["decision_log"] and {"raw", "parsed", "call", "latency"} <= e["decision_log"][0].keys() for e in good)
    assert all(len(e["trajectory"]) > 1 and e["reference"] and e["goal"] for e in good)
    s = results["summary"]
    assert s["episodes"] == 3 and s["scored"] == 2 and s["sr"] == 1.0 and s["outcomes"] == {"stop": 2, "reset failed": 1}
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert [r["episode_id"] for r in rows] == ["0", "1", "99"] and float(rows[0]["sr"]) == 1.0
    summary = (out / "summary.md").read_text()
    assert "| oracle | 2/3 |" in summary and "SPL (official: reference length)" in summary
    assert "| oracle | 2/3 |" in stdout
    pictures = sorted(p.name for p in (out / "plots").iterdir())
    assert pictures == ["episode-0.png", "metrics.png"]
    assert (out / "plots" / "episode-0.png").read_bytes()[:4] == b"\x89PNG"


def test_a_rerun_resumes_and_a_different_config_is_refused(oracle_run: tuple[Path, str], episodes: Path) -> None:
    out, _ = oracle_run
    lines = (out / "episodes.jsonl").read_text().count("\n")
    again = run_cli("eval", "--episodes", str(episodes), "--brain", "oracle", "--out", str(out), timeout=300)
    assert again.returncode == 0 and "resuming: 3 of 3 episodes already done" in again.stderr
    assert (out / "episodes.jsonl").read_text().count("\n") == lines
    other = run_cli("eval", "--episodes", str(episodes), "--brain", "rules", "--out", str(out), timeout=60)
    assert other.returncode == 2 and "another configuration" in other.stderr


def test_a_brain_that_never_stops_ends_on_its_budget_and_compare_tables_runs(
        oracle_run: tuple[Path, str], episodes: Path, tmp_path: Path) -> None:
    out = tmp_path / "random"
    done = run_cli("eval", "--episodes", str(episodes), "--brain", "random", "--limit", "2", "--max-steps", "3",
                   "--seed", "7", "--out", str(out), "--plots", "0", timeout=300)
    assert done.returncode == 0, done.stderr
    records = json.loads((out / "results.json").read_text())["episodes"]
    assert all(r["steps"] <= 3 + 20 and r["outcome"] in ("stop", "budget: steps") for r in records), records
    table = run_cli("eval", "compare", str(oracle_run[0]), str(out), "--plot", str(tmp_path / "bars.png"))
    assert table.returncode == 0 and "| oracle |" in table.stdout and "| random |" in table.stdout
    assert (tmp_path / "bars.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_inputs_are_refused_clearly(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json.gz"
    bad.write_bytes(gzip.compress(b'{"episodes": [{"episode_id": 1}]}'))
    done = run_cli("eval", "--episodes", str(bad), "--out", str(tmp_path / "o"))
    assert done.returncode == 2 and "cannot use" in done.stderr
    missing = run_cli("eval", "--episodes", str(tmp_path / "nope.json"), "--out", str(tmp_path / "o"))
    assert missing.returncode == 2 and "cannot use" in missing.stderr
    assert run_cli("eval", "--map-source", "lidar").returncode == 2
    assert "unknown ablation" in run_cli("eval", "--ablate", "everything").stderr
    assert "no readable results.json" in run_cli("eval", "compare", str(tmp_path)).stderr
