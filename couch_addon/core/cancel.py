"""Cancelling long work (a rollout, a batch of variants) without changing the rollout code.

The rollouts already call a `progress(fraction)` callback about once a second of motion; a `Job`
is such a callback that also raises `Cancelled` once someone asked it to stop, which unwinds the
rollout before it returns anything. The UI thread asks (`Job.cancel()`, e.g. on Esc) while the
rollout runs on a worker thread (`Worker`); scripts and tests can pass `should_cancel` to stop a
blocking run at a given fraction. Nothing here touches Blender: the caller only changes its scene
after a job finished uncancelled, so a cancelled job leaves the scene as it was.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class Cancelled(Exception):
    """The user (or a script) cancelled the work; nothing was changed."""


class Job:
    """A progress callback that records the fraction done and raises `Cancelled` when cancelled.

    `on_progress(fraction)` is forwarded every call (a progress bar); `should_cancel(fraction)`,
    when given, is asked every call too (a script's time limit, a test)."""

    def __init__(self, on_progress: Callable[[float], None] | None = None,
                 should_cancel: Callable[[float], bool] | None = None) -> None:
        self.fraction = 0.0
        self.calls = 0
        self._cancel = threading.Event()
        self._on_progress = on_progress
        self._should_cancel = should_cancel

    def cancel(self) -> None:
        """Ask the work to stop at its next progress call (safe from any thread)."""
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def check(self) -> None:
        """Raise `Cancelled` if cancellation was asked for (for the steps between progress calls)."""
        if self._cancel.is_set():
            raise Cancelled

    def __call__(self, fraction: float) -> None:
        self.fraction, self.calls = float(fraction), self.calls + 1
        if self._on_progress is not None:
            self._on_progress(self.fraction)
        if self._should_cancel is not None and self._should_cancel(self.fraction):
            self._cancel.set()
        self.check()


class Worker:
    """`fn(job)` on a daemon thread: poll `done`, then read `result` or `error` (a `Cancelled` when the
    job was cancelled). Only pure computation belongs in `fn` (no Blender data: it is not thread-safe)."""

    def __init__(self, fn: Callable[[Job], Any], job: Job | None = None) -> None:
        self.job = job if job is not None else Job()
        self.result: Any = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn,), daemon=True)
        self._thread.start()

    def _run(self, fn: Callable[[Job], Any]) -> None:
        try:
            self.result = fn(self.job)
            self.job.check()          # cancelled after the last progress call: still cancelled
        except BaseException as e:    # handed to the UI thread, which reports it
            self.error = e

    @property
    def done(self) -> bool:
        return not self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the work ended (or `timeout` seconds passed); True when it ended."""
        self._thread.join(timeout)
        return self.done
