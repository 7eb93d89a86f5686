"""Prometheus metrics of the gateway: tasks, events, skill-call latencies, HTTP requests.

Skill latencies come from the brain's decision events (observe, perceive, policy, motion skill),
so one scrape of the gateway shows where a robot's decision time goes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics


from agentvln.shared.contracts.brain import DecisionRecord, TaskEvent

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120)
disable_created_metrics()  # the *_created series double the output and nobody graphs them
PHASES = {"observe_s": "observe", "perceive_s": "perceive", "policy_s": "policy", "skill_s": "motion"}


class Metrics:
    def __init__(self, task_counts: Callable[[], dict[str, int]]) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.submitted = Counter("agentvln_tasks_submitted", "tasks submitted through the gateway", ["robot"],
                                 registry=r)
        self.finished = Counter("agentvln_tasks_finished", "tasks that reached a terminal state", ["robot", "state"],
                                registry=r)
        self.events = Counter("agentvln_task_events", "task events recorded", ["kind"], registry=r)
        self.bad_events = Counter("agentvln_task_events_malformed", "task events that failed validation", registry=r)
        self.refused_events = Counter("agentvln_task_events_refused", "well-formed live task events not recorded "
                                      "(unknown_task, no_brain, other_robot, key_mismatch, after_end, seq_ahead)",
                                      ["reason"], registry=r)
        self.refused_streams = Counter("agentvln_streams_refused", "SSE and WebSocket streams refused at a cap",
                                       ["cap"], registry=r)
        self.event_lag = Histogram("agentvln_task_event_lag_seconds", "brain publish to gateway record",
                                   buckets=LATENCY_BUCKETS, registry=r)
        self.skill_latency = Histogram("agentvln_skill_latency_seconds", "time per decision phase",
                                       ["robot", "phase"], buckets=LATENCY_BUCKETS, registry=r)
        self.http = Histogram("agentvln_http_request_seconds", "HTTP request latency", ["method", "route", "status"],
                              buckets=LATENCY_BUCKETS, registry=r)
        tasks = Gauge("agentvln_tasks", "task records by state", ["state"], registry=r)
        for state in ("queued", "running", "succeeded", "failed", "cancelled"):
            tasks.labels(state).set_function(lambda s=state: task_counts().get(s, 0))

    def observe_event(self, event: TaskEvent, robot: str, live: bool) -> None:
        self.events.labels(event.kind).inc()
        if live:  # a caught-up event's lag is the outage, not the pipeline
            self.event_lag.observe(max(0.0, time.time() - event.stamp))
        if event.kind == "state" and event.state is not None and event.state.terminal:
            self.finished.labels(robot, event.state.value).inc()
        if not isinstance(event.data, DecisionRecord):
            return
        latency = event.data.latency
        for field, phase in PHASES.items():
            value = getattr(latency, field) if latency is not None else -1.0
            if value >= 0:
                self.skill_latency.labels(robot, phase).observe(value)
