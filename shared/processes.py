"""Child processes of the `agentvln` commands that run others (`up`, `eval`): started, watched, stopped,
and (``Supervisor``, what `agentvln up` uses) restarted when they die.

Each child gets its own session, so a Ctrl-C reaches the parent alone, which then stops the
children in its own order; output goes to a log file (appended, across restarts).
"""

from __future__ import annotations

import signal
import subprocess
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from pydantic import BaseModel, ConfigDict, Field, model_validator

BAD_CONFIGURATION = 2
"""The exit status of an `agentvln` command whose settings were refused: restarting it cannot help."""


@dataclass
class ChildProcess:
    name: str
    argv: list[str]
    env: dict[str, str]
    log_path: Path
    popen: subprocess.Popen[bytes] | None = None
    _log: IO[bytes] | None = field(default=None, repr=False)

    def start(self) -> None:
        if self._log is not None:
            self._log.close()
        self._log = self.log_path.open("ab")
        self.popen = subprocess.Popen(self.argv, env=self.env, stdout=self._log, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, start_new_session=True)

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.returncode

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def note(self, line: str) -> None:
        """A line of the supervisor's own in the child's log (why it was restarted), between its runs."""
        if self._log is not None:
            self._log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {line} ===\n".encode())
            self._log.flush()

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM, then SIGKILL after ``timeout`` seconds."""
        if self.popen is not None and self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)
        if self._log is not None:
            self._log.close()
            self._log = None


def describe_exit(returncode: int | None) -> str:
    """An exit status in words: ``status 1``, ``killed by SIGKILL``."""
    if returncode is None:
        return "still running"
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"status {returncode}"


class RestartPolicy(BaseModel):
    """When a child that exited on its own is started again (compose's ``restart:``, with a limit).

    The n-th restart within ``window_s`` waits ``backoff_s * 2**(n-1)``, at most ``backoff_max_s``; a
    child that has already been restarted ``max_restarts`` times within the window is given up (left
    down). A child that ran ``window_s`` without dying starts again from the first delay. A child that
    exits with ``BAD_CONFIGURATION`` is given up at once.
    """

    model_config = ConfigDict(frozen=True)

    max_restarts: int = Field(default=5, ge=0, le=1000, description="restarts within the window; 0: never")
    window_s: float = Field(default=60.0, gt=0, le=86400)
    backoff_s: float = Field(default=1.0, ge=0, le=3600, description="the first restart's delay")
    backoff_max_s: float = Field(default=30.0, ge=0, le=3600)

    @model_validator(mode="after")
    def _ordered(self) -> RestartPolicy:
        if self.backoff_max_s < self.backoff_s:
            raise ValueError(f"the longest backoff ({self.backoff_max_s:g} s) is below the first "
                             f"({self.backoff_s:g} s)")
        return self

    def delay(self, recent: int) -> float:
        """The wait before the restart that follows ``recent`` restarts within the window."""
        return min(self.backoff_max_s, self.backoff_s * 2.0 ** min(recent, 60))


@dataclass
class _Watch:
    child: ChildProcess
    restarts: deque[float] = field(default_factory=deque)  # when each restart within the window happened
    due: float | None = None  # a restart is scheduled for then
    given_up: bool = False


class Supervisor:
    """Restarts the children that die, per a ``RestartPolicy``, and says why in ``report`` and their logs.

    ``poll`` does one round (call it every fraction of a second); it never blocks on a backoff, so the
    caller keeps answering signals. The caller stops polling before it stops the children itself.
    """

    def __init__(self, children: Sequence[ChildProcess], policy: RestartPolicy, report: Callable[[str], None],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.policy, self.report, self.clock = policy, report, clock
        self._watches = [_Watch(child) for child in children]

    @property
    def given_up(self) -> list[str]:
        """Names of the children left down for good."""
        return [w.child.name for w in self._watches if w.given_up]

    def restarts(self, name: str) -> int:
        """Restarts of ``name`` within the current window."""
        return next(len(w.restarts) for w in self._watches if w.child.name == name)

    def poll(self) -> list[str]:
        """Restart what is due, schedule what died; the names given up in this round."""
        now = self.clock()
        gave_up = []
        for watch in self._watches:
            child = watch.child
            if watch.given_up:
                continue
            if watch.due is not None:
                if now >= watch.due:
                    watch.due = None
                    watch.restarts.append(now)
                    child.note(f"agentvln up: restart {len(watch.restarts)} of at most {self.policy.max_restarts} "
                               f"within {self.policy.window_s:g} s")
                    child.start()
                continue
            if child.alive() or child.popen is None:
                continue
            while watch.restarts and now - watch.restarts[0] > self.policy.window_s:
                watch.restarts.popleft()
            how = describe_exit(child.returncode)
            if child.returncode == BAD_CONFIGURATION or len(watch.restarts) >= self.policy.max_restarts:
                watch.given_up = True
                gave_up.append(child.name)
                why = ("its configuration was refused" if child.returncode == BAD_CONFIGURATION else
                       f"it was restarted {len(watch.restarts)} times within {self.policy.window_s:g} s")
                child.note(f"agentvln up: {child.name} exited ({how}); {why}: giving up")
                self.report(f"{child.name} exited ({how}) and stays down: {why} (max {self.policy.max_restarts}); "
                            f"its log ({child.log_path}):\n{child.tail()}")
                continue
            delay = self.policy.delay(len(watch.restarts))
            watch.due = now + delay
            self.report(f"{child.name} exited ({how}); restarting it in {delay:.1f} s (restart "
                        f"{len(watch.restarts) + 1} of at most {self.policy.max_restarts} within "
                        f"{self.policy.window_s:g} s); its log ({child.log_path}):\n{child.tail()}")
        return gave_up
