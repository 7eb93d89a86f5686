"""What a run leaves behind: results.json, episodes.csv, summary.md, metric bars; and comparisons."""

from __future__ import annotations

import csv
import json
import platform
from collections import Counter
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from agentvln.evaluation.metrics import summarize
from agentvln.evaluation.runner import EpisodeRecord, RunConfig

STANDARD = ("ne", "os", "sr", "spl", "ndtw", "sdtw")
OFFICIAL = ("official_os", "official_spl")
HEADERS = {"ne": "NE (m)", "os": "OS", "sr": "SR", "spl": "SPL", "ndtw": "nDTW", "sdtw": "SDTW",
           "official_os": "OS (official: Euclidean)", "official_spl": "SPL (official: reference length)"}


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "machine": f"{platform.machine()} ({platform.system()})"}
    for package in ("agentvln", "eclipse-zenoh", "mujoco-core", "numpy", "torch", "transformers"):
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            pass
    return out


def summary(config: RunConfig, records: list[EpisodeRecord], run: tuple[int, float] | None = None) -> dict[str, Any]:
    """Means and counts; ``run`` is (episodes run, seconds) of this invocation (a resumed run ran fewer)."""
    scored = [r for r in records if r.metrics is not None]
    means = summarize([r.metrics for r in scored])  # type: ignore[misc]
    means.pop("episodes", None)
    out: dict[str, Any] = {"run": config.name, "episodes": len(records), "scored": len(scored), **means}
    out.pop("path_length", None)
    for field in ("steps", "decisions", "vlm_calls", "parse_failures", "collisions", "wall_s"):
        out[f"mean_{field}"] = float(np.mean([getattr(r, field) for r in records])) if records else 0.0
    out["mean_path_length"] = float(np.mean([r.metrics.path_length for r in scored])) if scored else 0.0  # type: ignore[union-attr]
    out["outcomes"] = dict(Counter(_outcome_class(r.outcome) for r in records).most_common())
    out["robots"] = _per_robot(records)
    out["reruns"] = sum(1 for r in records if r.reruns)
    if run and run[0] and run[1] > 0:
        out["last_invocation"] = {"episodes": run[0], "seconds": round(run[1], 1),
                                  "episodes_per_minute": run[0] / run[1] * 60}
    return out


def _per_robot(records: list[EpisodeRecord]) -> dict[str, dict[str, float]]:
    """Per robot (a host, when each host has one): episodes, the seconds they took, and episodes per minute of
    that busy time - a host's own throughput, whatever the others did."""
    out: dict[str, dict[str, float]] = {}
    for robot in sorted({r.robot for r in records}):
        mine = [r for r in records if r.robot == robot]
        busy = sum(r.wall_s for r in mine)
        out[robot] = {"episodes": len(mine), "busy_s": round(busy, 1),
                      "episodes_per_minute": round(len(mine) / busy * 60, 2) if busy > 0 else 0.0}
    return out


def _outcome_class(outcome: str) -> str:
    """Group outcomes for counting: 'error: sim/reset ...' and 'error: planner ...' stay apart by head."""
    if outcome.startswith("error: "):
        return "error: " + outcome[7:].split(" ")[0]
    if outcome.startswith("reset failed"):
        return "reset failed"
    return outcome


def write_outputs(folder: Path, config: RunConfig, records: list[EpisodeRecord],
                  run: tuple[int, float] | None) -> dict[str, Any]:
    s = summary(config, records, run)
    results = {"config": config.model_dump(), "versions": _versions(), "summary": s,
               "episodes": [r.model_dump() for r in records]}
    (folder / "results.json").write_text(json.dumps(results, indent=1, default=str))
    _csv(folder / "episodes.csv", records)
    (folder / "summary.md").write_text(markdown([s]))
    bars(folder / "plots" / "metrics.png", [s])
    return s


def _csv(path: Path, records: list[EpisodeRecord]) -> None:
    fields = ["episode_id", "scene_id", "robot", "outcome", *STANDARD, *OFFICIAL, "path_length", "shortest", "steps",
              "decisions", "vlm_calls", "parse_failures", "collisions", "wall_s", "instruction"]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for r in records:
            row: dict[str, Any] = {k: getattr(r, k) for k in fields if hasattr(r, k)}
            if r.metrics is not None:
                row.update({k: round(getattr(r.metrics, k), 4) for k in (*STANDARD, *OFFICIAL, "path_length")})
            writer.writerow(row)


def markdown(summaries: list[dict[str, Any]]) -> str:
    """One row per run: the VLN-CE metrics, then the official AgentVLN variants, then costs."""
    head = ["run", "episodes", *(HEADERS[k] for k in STANDARD), *(HEADERS[k] for k in OFFICIAL),
            "steps", "decisions", "VLM calls", "parse failures", "s / episode"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        pct = [f"{s.get(k, 0) * 100:.1f}" for k in STANDARD[1:]]
        official = [f"{s.get(k, 0) * 100:.1f}" for k in OFFICIAL]
        lines.append("| " + " | ".join([
            str(s["run"]), f"{s['scored']}/{s['episodes']}", f"{s.get('ne', float('nan')):.2f}", *pct, *official,
            f"{s['mean_steps']:.0f}", f"{s['mean_decisions']:.1f}", f"{s['mean_vlm_calls']:.1f}",
            f"{s['mean_parse_failures']:.2f}", f"{s['mean_wall_s']:.1f}"]) + " |")
    notes = ["", "SR, OS, SPL, nDTW, SDTW in %; VLN-CE definitions (success distance 3 m, geodesic). The two",
             "'official' columns follow the AgentVLN code's variants and are not comparable with VLN-CE numbers."]
    outcomes = [f"- {s['run']}: " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()) for s in summaries]
    return "\n".join([*lines, *notes, "", "Outcomes:", *outcomes, ""])


def bars(path: Path, summaries: list[dict[str, Any]]) -> None:
    """Metric bars, one group per metric, one bar per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    metrics = ["sr", "os", "spl", "ndtw", "sdtw"]
    fig, ax = plt.subplots(figsize=(min(12.0, 5 + 0.5 * len(metrics) * max(1, len(summaries)) / 2), 4.5), dpi=100)
    width = 0.8 / max(1, len(summaries))
    x = np.arange(len(metrics))
    for i, s in enumerate(summaries):
        ax.bar(x + i * width, [s.get(m, 0) * 100 for m in metrics], width, label=str(s["run"]))
    ax.set_xticks(x + width * (len(summaries) - 1) / 2, [HEADERS[m] for m in metrics])
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("VLN-CE metrics")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def load_summary(folder: Path) -> dict[str, Any]:
    path = folder / "results.json"
    try:
        return dict(json.loads(path.read_text())["summary"])
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{folder} has no readable results.json ({exc})") from None
