"""Who commands motion, and whether they are still there: motion stops with its commander.

A ``SkillClient`` declares a liveliness token ``<ns>/<robot>/commander/<id>`` before its first call and
names ``<id>`` in each call (``?commander=<id>``; a velocity stream command carries it as
``commander``). ``Commanders`` is one liveliness subscriber per process that knows which of those
tokens are alive and tells the watchers of one when it goes: zenoh drops a token when its session
closes (at once) or when its link's lease runs out (a killed or cut-off process, about 2 s). A
token that never appears within ``grace_s`` of a watch counts as gone, so a caller that named an
id it does not hold cannot keep a motion running either. That grace is 3 s: a real caller's token
travels ahead of its first call, but a loaded router can hold it back for a while, and a token
that goes is acted on at once whatever the grace.
"""

from __future__ import annotations

import functools
import itertools
import logging
import threading
from collections.abc import Callable

import zenoh

from agentvln.shared.keys import Keys

log = logging.getLogger(__name__)
OnLost = Callable[[str], None]
"""Called with why (in words), on a zenoh or timer thread: hand over to a loop before touching its state."""


class Commanders:
    """The live commander tokens of one robot, and who to tell when one goes."""

    def __init__(self, session: zenoh.Session, keys: Keys, grace_s: float = 3.0) -> None:
        self.session, self.keys, self.grace_s = session, keys, grace_s
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._watchers: dict[str, dict[int, OnLost]] = {}
        self._ids = itertools.count()
        self._subscriber: zenoh.Subscriber | None = None

    def start(self) -> None:
        self._subscriber = self.session.liveliness().declare_subscriber(
            self.keys.all_commanders, zenoh.handlers.Callback(self._on_sample, indirect=False), history=True)

    def close(self) -> None:
        if self._subscriber is not None:
            try:
                self._subscriber.undeclare()
            except zenoh.ZError:  # the session is already closed
                pass
            self._subscriber = None

    def alive(self, commander: str) -> bool:
        with self._lock:
            return commander in self._alive

    def watch(self, commander: str, on_lost: OnLost) -> Callable[[], None]:
        """Call ``on_lost`` once when ``commander``'s token goes (or has not appeared within ``grace_s``).
        Returns the function that ends the watch (idempotent)."""
        token = next(self._ids)
        with self._lock:
            self._watchers.setdefault(commander, {})[token] = on_lost
            seen = commander in self._alive
        timer: threading.Timer | None = None
        if not seen:
            timer = threading.Timer(self.grace_s, self._expire, (commander, token))
            timer.daemon = True
            timer.start()

        def unwatch() -> None:
            if timer is not None:
                timer.cancel()
            with self._lock:
                watchers = self._watchers.get(commander)
                if watchers is not None:
                    watchers.pop(token, None)
                    if not watchers:
                        del self._watchers[commander]

        return unwatch

    def _on_sample(self, sample: zenoh.Sample) -> None:
        commander = self.keys.parse_commander(str(sample.key_expr))
        if commander is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._alive.add(commander)
            return
        with self._lock:
            self._alive.discard(commander)
            lost = list(self._watchers.pop(commander, {}).values())
        if lost:
            log.warning("commander %s went away: stopping the %d motion(s) it commanded", commander, len(lost))
        for on_lost in lost:
            _tell(on_lost, f"the commander {commander} went away (its liveliness token is gone)")

    def _expire(self, commander: str, token: int) -> None:
        with self._lock:
            if commander in self._alive:
                return
            watchers = self._watchers.get(commander, {})
            on_lost = watchers.pop(token, None)
            if not watchers:
                self._watchers.pop(commander, None)
        if on_lost is not None:
            log.warning("commander %s has no liveliness token: stopping its motion", commander)
            _tell(on_lost, f"the commander {commander} holds no liveliness token "
                           f"(none appeared within {self.grace_s:g} s)")


def _tell(on_lost: OnLost, why: str) -> None:
    try:
        on_lost(why)
    except Exception:  # one watcher's bug must not keep the others from stopping
        log.exception("stopping a motion whose commander went away failed")


class CommanderFollower:
    """A body's velocity: held for whoever commanded it last, zeroed (``on_lost``) when that commander goes."""

    def __init__(self, commanders: Commanders | None, on_lost: OnLost) -> None:
        self.commanders, self.on_lost = commanders, on_lost
        self.commander: str | None = None
        self._unwatch: Callable[[], None] | None = None
        self._lock = threading.Lock()

    def follow(self, commander: str | None) -> None:
        """The latest command came from ``commander`` (None: an unnamed one, not watched)."""
        if self.commanders is None:
            return
        with self._lock:
            if commander == self.commander:
                return
            if self._unwatch is not None:
                self._unwatch()
            self.commander, self._unwatch = commander, None
            if commander is not None:
                self._unwatch = self.commanders.watch(commander, functools.partial(self._lost, commander))

    def _lost(self, commander: str, why: str) -> None:
        with self._lock:
            if commander != self.commander:  # a newer commander took over meanwhile
                return
            self.commander, self._unwatch = None, None
        self.on_lost(why)
