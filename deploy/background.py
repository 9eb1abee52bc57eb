"""Run a recorder's hooks on a thread of their own (no Rerun here: a robot that records to a
:mod:`deploy.tape` never loads it)."""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


class BackgroundRecorder:
    """Runs a recorder's hooks on its own thread, in order, so that logging stays off the
    node's critical path (a lockstep world spends much of each tick waiting on the network;
    the logging thread uses those gaps). The node hands over snapshots it never mutates
    again (engine states are copied on every step and commit). ``close()`` drains the
    queue, then closes the inner recorder."""

    _STOP = object()

    def __init__(self, inner, max_queue: int = 4096):
        import queue
        import threading

        self.inner = inner
        self._q: queue.Queue = queue.Queue(maxsize=max_queue)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._closed = False
        self.failed = 0
        """Hook calls that raised (a full disk fails every one of them: said once, not each time)."""

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is self._STOP:
                return
            name, args = item
            try:
                getattr(self.inner, name)(*args)
            except Exception as exc:  # a logging failure must never take the node down
                self.failed += 1
                if self.failed == 1:  # one line, not a traceback a tick (a full disk fails them all)
                    log.error("recording: the %s hook failed (%s: %s); the run goes on, its recording may miss "
                              "what follows (later failures at DEBUG)", name, type(exc).__name__, exc)
                log.debug("recorder hook %s failed", name, exc_info=True)

    def _put(self, name: str, *args) -> None:
        if not self._closed:
            self._q.put((name, args))  # blocks when far behind: bounded memory

    def tick(self, st, world, hops_matrix=None) -> None:
        self._put("tick", st, world, None if hops_matrix is None else np.array(hops_matrix))

    def event(self, tick: int, text: str, level: str = "INFO") -> None:
        self._put("event", tick, text, level)

    def summary(self, metrics) -> None:
        self._put("summary", dict(metrics))

    def observe(self, tick: int, belief: np.ndarray, remaining_path: np.ndarray, pose) -> None:
        self._put("observe", tick, belief.copy(), np.array(remaining_path), tuple(pose))

    def decision(self, tick: int, decision, probs=None) -> None:
        self._put("decision", tick, decision, None if probs is None else np.array(probs))

    def final_belief(self, belief: np.ndarray) -> None:
        self._put("final_belief", belief.copy())

    @property
    def decisions_logged(self) -> int:
        return getattr(self.inner, "decisions_logged", 0)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._q.put(self._STOP)
        self._thread.join(timeout=60)
        self.inner.close()
