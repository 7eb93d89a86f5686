"""AgentVLN-Instruct schema v3, as the official dataset tool writes and its training loader reads it.

One columnar ``exploration_data.json``: ``schema_version``, ``generation_config``, ``tasks`` (one
entry per episode, each column a list with one entry per step) and ``visibility_map``. Frames live
in one LMDB per scene under ``{task_id}/rgb/step_{step:04d}`` (PNG by default, or JPEG; BGR as OpenCV
writes it; the official tool writes JPEG at quality 85 and reads either).

Our extensions are extra per-task columns the official loader ignores: ``perturbed`` (the step's
executed action was a deliberate off-path perturbation, not the expert's label),
``executed_actions``, and ``qd_pcot`` (null, or a QD-PCoT round at a target step under ambiguity:
the ``perception/measure`` question the expert asks, the answer, and the target pixel it then gives).
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Literal

from pydantic import BaseModel

SCHEMA_VERSION = 3
VISIBILITY_MAP = {"VISIBLE": 0, "BEHIND": 1, "LEFT": 2, "RIGHT": 3, "ABOVE": 4, "BELOW": 5}
ACTIONS = {0: "STOP", 1: "FORWARD", 2: "TURN_LEFT", 3: "TURN_RIGHT"}
ACTION_CODES = {"stop": 0, "forward": 1, "left": 2, "right": 3}
MAX_CHUNK = 4

COLUMNS = ("topdown_coords", "pixel_coords", "world_coords", "visibility_status", "history_info",
           "trajectory_pixel", "trajectory_world", "trajectory_status", "trajectory_goal_distances",
           "trajectory_is_endpoint", "actions", "floor_ids", "floor_heights", "floor_transition",
           "expert_candidate_indices")
EXTENSION_COLUMNS = ("perturbed", "executed_actions", "qd_pcot")


class GenerationConfig(BaseModel):
    """The official keys and defaults, plus ours (perturbation) at the end."""

    waypoint_radius_m: float = 0.5
    stop_radius_m: float = 1.0
    endpoint_target_radius_m: float = 1.0
    min_unexplored_area_m2: float = 2.0
    expert_candidate_match_distance_m: float = 2.0
    trajectory_sample_interval_m: float = 0.25
    update_interval: int = 1
    actuation_noise_factor: float = 0.0
    actuation_noise_seed: int = 42
    actuation_noise_distribution: str = "symmetric_uniform_relative_v1"
    actuation_noise_verbose: bool = False
    max_steps: int = 500
    trajectory_max_distance_m: float = 10.0
    perturbation_rate: float = 0.0
    perturbation_seed: int = 7
    qd_pcot: bool = True
    image_format: Literal["png", "jpeg"] = "png"  # png: lossless, the pixels the brain sees (official: jpeg q85)


def lmdb_key(task_id: str, step: int, kind: str = "rgb") -> bytes:
    return f"{task_id}/{kind}/step_{step:04d}".encode()


# -- the training label of a step (VLNNavDataset._determine_output_mode) -----------------------

def output_mode(task: dict[str, Any], i: int) -> str:
    """stop, action, target or waypoint: the official stage routing by target visibility."""
    action = task["actions"][i]
    if action == 0:
        return "stop"
    if task["floor_transition"][i]:
        return "action"
    if task["trajectory_is_endpoint"][i] and task["trajectory_pixel"][i] is not None and task["trajectory_status"][i] == 0:
        return "target"
    k = task["expert_candidate_indices"][i]
    if k is not None and 0 <= k < len(task["pixel_coords"][i]) and task["visibility_status"][i][k] == 0:
        return "waypoint"
    return "action"


def samples(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Every saved step is a sample, except the steps an action chunk swallowed (up to 4 per chunk)."""
    out: list[dict[str, Any]] = []
    n = len(task["actions"])
    i = 0
    while i < n:
        if task["actions"][i] is None:
            i += 1
            continue
        mode = output_mode(task, i)
        if mode == "action":
            chunk = [task["actions"][i]]
            j = i + 1
            while (len(chunk) < MAX_CHUNK and j < n and task["actions"][j] == task["actions"][i]
                   and task["floor_transition"][j] == task["floor_transition"][i] and output_mode(task, j) == "action"):
                chunk.append(task["actions"][j])
                j += 1
            out.append({"step": i, "mode": "action", "actions": chunk})
            i += len(chunk)
            continue
        if mode == "stop":
            out.append({"step": i, "mode": "stop"})
        elif mode == "target":
            out.append({"step": i, "mode": "target", "pixel": task["trajectory_pixel"][i]})
        else:
            k = task["expert_candidate_indices"][i]
            out.append({"step": i, "mode": "waypoint", "pixel": task["pixel_coords"][i][k], "candidate": k})
        i += 1
    return out


# -- the official contract (validate_dataset_contract) ---------------------------------------

def validate(data: dict[str, Any]) -> list[str]:
    """Every way the file breaks the contract, as sentences (empty: valid)."""
    errors: list[str] = []
    if data.get("schema_version") != SCHEMA_VERSION:
        errors.append(f"schema_version is {data.get('schema_version')!r}, not {SCHEMA_VERSION}")
    if data.get("visibility_map") != VISIBILITY_MAP:
        errors.append("visibility_map differs from the official one")
    stop_radius = float((data.get("generation_config") or {}).get("stop_radius_m", 1.0))
    endpoint_radius = float((data.get("generation_config") or {}).get("endpoint_target_radius_m", 1.0))
    for t in data.get("tasks", []):
        name = f"task {t.get('task_id')!r}"
        lengths = {c: len(t.get(c, [])) for c in COLUMNS}
        if len(set(lengths.values())) != 1 or lengths["actions"] != t.get("total_steps"):
            errors.append(f"{name}: column lengths differ ({lengths}, total_steps {t.get('total_steps')})")
            continue
        actions = t["actions"]
        if any(a not in (None, 0, 1, 2, 3) for a in actions):
            errors.append(f"{name}: actions outside 0-3")
        saved = [a for a in actions if a is not None]
        stops = [i for i, a in enumerate(actions) if a == 0]
        reached = t.get("termination_reason") == "reached_goal"
        if bool(t.get("success")) != reached:
            errors.append(f"{name}: success is {t.get('success')} but termination_reason is {t.get('termination_reason')}")
        if reached:
            if stops != [len(actions) - 1] or not saved:
                errors.append(f"{name}: a successful task needs exactly one STOP, at its last step")
            if (t.get("final_geodesic_distance") or 0) > stop_radius + 1e-6:
                errors.append(f"{name}: success {t.get('final_geodesic_distance')} m from the goal (> {stop_radius})")
        elif stops:
            errors.append(f"{name}: a failed task has a STOP")
        for i, transition in enumerate(t["floor_transition"]):
            if transition and (t["pixel_coords"][i] or t["trajectory_pixel"][i] is not None):
                errors.append(f"{name}: step {i} is a floor transition with coordinate labels")
        for i, endpoint in enumerate(t["trajectory_is_endpoint"]):
            d = t["trajectory_goal_distances"][i]
            if endpoint and (d is None or d > endpoint_radius + 1e-6):
                errors.append(f"{name}: step {i} is an endpoint {d} m from the goal")
        for i, (px, wc, vis) in enumerate(zip(t["pixel_coords"], t["world_coords"], t["visibility_status"], strict=True)):
            if not (len(px) == len(wc) == len(vis) == len(t["topdown_coords"][i])):
                errors.append(f"{name}: step {i} candidate lists differ in length")
            k = t["expert_candidate_indices"][i]
            if k is not None and not 0 <= k < len(px):
                errors.append(f"{name}: step {i} expert candidate {k} of {len(px)}")
    return errors


def audit(data: dict[str, Any]) -> dict[str, Any]:
    """Label counts per mode, candidate recall, label conflicts (same frame, different labels)."""
    modes: Counter[str] = Counter()
    with_target = matched = 0
    for t in data.get("tasks", []):
        for s in samples(t):
            modes[s["mode"]] += 1
        for i, status in enumerate(t["trajectory_status"]):
            if status == 0 and t["actions"][i] not in (None, 0):
                with_target += 1
                matched += t["expert_candidate_indices"][i] is not None
    return {"tasks": len(data.get("tasks", [])), "samples": sum(modes.values()), "modes": dict(modes),
            "successful_tasks": sum(bool(t.get("success")) for t in data.get("tasks", [])),
            "candidate_recall_at_5": matched / with_target if with_target else None}
