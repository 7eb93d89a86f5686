"""One expert rollout in the simulator, labelled per step as the official dataset tool labels it.

The expert follows the episode's reference waypoints (a waypoint is passed within 0.5 m geodesic)
along shortest paths and stops within 1.0 m of the goal. Per saved step: the privileged candidates
(the truth map with a fog of war, as the official code reads its navmesh), the trajectory target
(the farthest point of the remaining expert path within 10 m that is visible and passes the depth
test), the endpoint flag, the matched expert candidate, and the action. Actuation noise comes from
the simulator; ``perturbation_rate`` replaces that share of executed actions with a random one, so
the expert's later labels show recovery (self-correction samples).
"""

from __future__ import annotations

import itertools
import math
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agentvln.dataset.schema import GenerationConfig
from agentvln.services.perception.candidates import CandidateConfig, candidates_from_map
from agentvln.services.perception.truthmap import TruthMap
from agentvln.services.sim.episodes import Episode
from agentvln.services.sim.world import SimWorld
from agentvln.shared.geometry import project_to_image, subdivide
from agentvln.shared.messages import CandidateWaypoint, RGBDFrame
from agentvln.shared.model_input import candidate_pixels

MOTIONS = {1: ("forward", 1.0), 2: ("turn", 1.0), 3: ("turn", -1.0)}  # action code -> sim primitive, sign
STUCK_STEPS = 80  # steps without getting 5 cm nearer the goal: the expert gave up


@dataclass
class Rollout:
    task: dict[str, Any]
    frames: list[np.ndarray] = field(default_factory=list)  # RGB per saved step


class Expert:
    def __init__(self, world: SimWorld, episode: Episode, config: GenerationConfig) -> None:
        self.world, self.episode, self.config = world, episode, config
        assert world.grid is not None
        self.grid = world.grid
        self.goal = episode.goal
        self.waypoints = [*episode.reference[1:], self.goal] if episode.reference else [self.goal]
        self.fields: dict[int, np.ndarray] = {}
        self.goal_field = self.grid.distance_field(*self.goal)[0]
        self.wp = 0
        self.escape: float | None = None

    def _field(self, i: int) -> np.ndarray:
        if i not in self.fields:
            self.fields[i] = self.grid.distance_field(*self.waypoints[i])[0]
        return self.fields[i]

    def goal_distance(self, p: tuple[float, float]) -> float:
        return self.grid.geodesic_in(self.goal_field, p)

    def remaining_path(self, here: tuple[float, float]) -> list[tuple[float, float]]:
        """Through the waypoints not yet passed to the goal, densified to the sample interval."""
        while self.wp < len(self.waypoints) - 1 and self.grid.geodesic_in(self._field(self.wp), here) <= \
                self.config.waypoint_radius_m:
            self.wp += 1
        path = [here]
        for target in self.waypoints[self.wp:]:
            leg = self.grid.shortest_path(path[-1], target)
            path += leg[1:] if leg else [target]
        return subdivide(path, self.config.trajectory_sample_interval_m)

    def action(self, here: tuple[float, float], yaw: float, path: list[tuple[float, float]],
               blocked: bool = False) -> int:
        """STOP near the goal; else face the farthest path point within 1.5 m in clear line of sight, and go.

        The line-of-sight test keeps the disc off corners the grid path cuts (a blocked move does
        not slide); after a blocked FORWARD the next action turns toward the path instead.
        """
        if self.goal_distance(here) <= self.config.stop_radius_m:
            return 0
        ahead = path[-1] if len(path) < 2 else path[1]
        for p in path[1:]:
            if math.dist(p, here) > 1.5:
                break
            if self.grid.segment_clear(here, p):
                ahead = p
        bearing = math.atan2(ahead[1] - here[1], ahead[0] - here[0])
        if blocked and self.escape is None:
            self.escape = self._escape_heading(here, yaw, bearing)
        if self.escape is not None:
            bearing = self.escape
        err = math.atan2(math.sin(bearing - yaw), math.cos(bearing - yaw))
        if abs(err) > self.world.turn_step / 2 + 1e-6:
            return 2 if err > 0 else 3
        self.escape = None
        return 1

    def _escape_heading(self, here: tuple[float, float], yaw: float, bearing: float) -> float | None:
        """The heading nearest the path's whose next forward step is clear (a committed way round)."""
        step, turn = self.world.forward_step, self.world.turn_step
        options = sorted((yaw + k * turn for k in range(-12, 13) if k),
                         key=lambda h: abs(math.atan2(math.sin(h - bearing), math.cos(h - bearing))))
        for h in options:
            if self.grid.segment_clear(here, (here[0] + step * math.cos(h), here[1] + step * math.sin(h))):
                return h
        return None


def trajectory_target(frame: RGBDFrame, path: list[tuple[float, float]], max_distance: float,
                      tolerance: float = 0.2, floor_z: float = 0.0) -> tuple[tuple[float, float] | None, int | None]:
    """The farthest visible point of the remaining path within ``max_distance`` (path length): (pixel, index)."""
    lengths = np.concatenate([[0.0], np.cumsum([math.dist(a, b) for a, b in itertools.pairwise(path)])])
    eligible = [i for i in range(len(path)) if lengths[i] <= max_distance]
    if not eligible:
        return None, None
    pts = np.array([[path[i][0], path[i][1], floor_z] for i in eligible])
    proj = project_to_image(frame.intrinsics, frame.pose, pts)
    depth = frame.depth
    h, w = depth.shape
    for j in range(len(eligible) - 1, -1, -1):
        if not proj.in_image[j]:
            continue
        u, v = proj.pixels[j]
        r, c = int(round(v)), int(round(u))
        patch = depth[max(0, r - 3):r + 4, max(0, c - 3):c + 4]
        valid = patch[np.isfinite(patch) & (patch > 0)]
        if valid.size and float(np.median(valid)) + tolerance >= proj.depth[j]:
            return (float(u), float(v)), eligible[j]
    return None, None


def rollout(world: SimWorld, episode: Episode, config: GenerationConfig, candidate_config: CandidateConfig,
            rng: random.Random) -> Rollout:
    world.load_episode(episode)
    expert = Expert(world, episode, config)
    truth = TruthMap(world.truth(navigable=True))  # the scene's navigability grid, as perception gets it from sim/truth
    cols: dict[str, list[Any]] = {k: [] for k in (
        "topdown_coords", "pixel_coords", "world_coords", "visibility_status", "history_info", "trajectory_pixel",
        "trajectory_world", "trajectory_status", "trajectory_goal_distances", "trajectory_is_endpoint", "actions",
        "floor_ids", "floor_heights", "floor_transition", "expert_candidate_indices", "perturbed", "executed_actions",
        "qd_pcot")}
    out = Rollout(task={})
    reason, best, since_best, blocked = "max_steps", math.inf, 0, False
    for _step in range(config.max_steps):
        body = world.require_body()
        here = (body.x, body.y)
        frame = world.observe()
        half_fov = math.atan((frame.intrinsics.width / 2) / frame.intrinsics.fx)
        truth.reveal(body.x, body.y, body.yaw, half_fov)
        candidates = candidates_from_map(truth.map, frame, candidate_config, classes=truth.classes(), source="truth",
                                         floor_z=0.0)
        path = expert.remaining_path(here)
        action = expert.action(here, body.yaw, path, blocked=blocked)
        pixel, index = trajectory_target(frame, path, config.trajectory_max_distance_m)
        _record(cols, expert, candidates, pixel, path[index] if index is not None else None, action)
        cols["qd_pcot"].append(_qd_pcot(world, episode, cols) if config.qd_pcot else None)
        out.frames.append(frame.rgb)
        if action == 0:
            reason = "reached_goal"
            cols["perturbed"].append(False)
            cols["executed_actions"].append(0)
            break
        executed = action
        perturbed = rng.random() < config.perturbation_rate
        if perturbed:
            executed = rng.choice([a for a in (1, 2, 3) if a != action])
        primitive, sign = MOTIONS[executed]
        moved = world.act(primitive, sign * (world.forward_step if primitive == "forward" else world.turn_step))
        blocked = primitive == "forward" and moved.collided
        cols["perturbed"].append(perturbed)
        cols["executed_actions"].append(executed)
        d = expert.goal_distance((world.require_body().x, world.require_body().y))
        best, since_best = (d, 0) if d < best - 0.05 else (best, since_best + 1)
        if since_best > STUCK_STEPS:
            reason = "follower_failure"
            break
    body = world.require_body()
    final = expert.goal_distance((body.x, body.y))
    out.task = {"scene_id": episode.scene_key, "task_id": str(episode.episode_id),
                "instruction": episode.instruction.instruction_text, "total_steps": len(cols["actions"]),
                "goal_world": [episode.goal[0], episode.goal[1], 0.0], "termination_reason": reason,
                "success": reason == "reached_goal" and final <= config.stop_radius_m,
                "final_geodesic_distance": round(final, 4), "floors": [{"floor_id": 0, "height": 0.0}], **cols}
    if out.task["termination_reason"] == "reached_goal" and not out.task["success"]:
        out.task["termination_reason"] = "follower_failure"
    return out


def _qd_pcot(world: SimWorld, episode: Episode, cols: dict[str, list[Any]]) -> dict[str, Any] | None:
    """Under ambiguity (the goal visible as a target and another object of its category in view), the
    expert first asks perception which one is which: the question, its answer, then the pixel."""
    label, instance = episode.info.get("goal_category"), episode.info.get("goal_instance")
    if not (cols["trajectory_is_endpoint"][-1] and cols["trajectory_pixel"][-1] and cols["actions"][-1] != 0
            and label and instance is not None):
        return None
    from agentvln.services.perception.detect import SimInstanceDetector
    from agentvln.services.perception.measure import answer_object

    assert world.scene is not None
    frame = world.observe(instances=True)
    seen = [d for d in SimInstanceDetector().detect(frame, world.scene.instance_categories()) if d.label == label]
    goal = [d for d in seen if d.instance == instance]
    if len(seen) < 2 or not goal:
        return None
    u, v = goal[0].pixel
    question = f"How far is the {label.replace('_', ' ')} <{u:.0f}, {v:.0f}> in front of me?"
    answer = answer_object(seen, label, (u, v))
    return {"skill": "perception/measure", "arguments": {"question": question}, "answer": answer.answer,
            "object_pixel": [round(u), round(v)], "pixel": cols["trajectory_pixel"][-1]}


def _record(cols: dict[str, list[Any]], expert: Expert, candidates: list[CandidateWaypoint],
            pixel: tuple[float, float] | None, target: tuple[float, float] | None, action: int) -> None:
    grid = expert.grid
    cols["topdown_coords"].append([list(grid.cell_of(c.world[0], c.world[1])) for c in candidates])
    # int(), not round(): the official code truncates here, and the brain's prompt truncates the same pixels
    cols["pixel_coords"].append([list(p) for p in candidate_pixels([c.pixel for c in candidates])])
    cols["world_coords"].append([[round(v, 4) for v in c.world] for c in candidates])
    cols["visibility_status"].append([0] * len(candidates))
    cols["history_info"].append([None] * len(candidates))
    cols["floor_ids"].append(0)
    cols["floor_heights"].append(0.0)
    cols["floor_transition"].append(False)
    cols["actions"].append(action)
    if target is None or pixel is None:
        cols["trajectory_pixel"].append(None)
        cols["trajectory_world"].append(None)
        cols["trajectory_status"].append(1)
        cols["trajectory_goal_distances"].append(None)
        cols["trajectory_is_endpoint"].append(False)
        cols["expert_candidate_indices"].append(None)
        return
    to_goal = expert.goal_distance(target)
    cols["trajectory_pixel"].append([int(pixel[0]), int(pixel[1])])  # truncated, as the official code does
    cols["trajectory_world"].append([round(target[0], 4), round(target[1], 4), 0.0])
    cols["trajectory_status"].append(0)
    cols["trajectory_goal_distances"].append(round(to_goal, 4))
    cols["trajectory_is_endpoint"].append(to_goal <= expert.config.endpoint_target_radius_m)
    index = None
    if candidates:
        field_ = grid.distance_field(*target)[0]
        dists = [grid.geodesic_in(field_, (c.world[0], c.world[1])) for c in candidates]
        k = int(np.argmin(dists))
        if dists[k] <= expert.config.expert_candidate_match_distance_m:
            index = k
    cols["expert_candidate_indices"].append(index)
