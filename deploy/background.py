"""Run a recorder's hooks on a thread of their own (no Rerun here: a robot that records to a
:mod:`deploy.tape` never loads it)."""

from __future__ import annotations

import logging
import time

import numpy as np

log = logging.getLogger(__name__)

MAX_QUEUE_BYTES = 32 << 20
"""Default bound on the bytes a recorder's queue holds (see :func:`held_bytes`): a robot that
records stays under its 150 MB target even with its recorder this far behind."""


def held_bytes(args) -> int:
    """The bytes of array data a queued hook call keeps alive: its numpy arguments, and the
    numpy fields of an argument that has them (an engine state handed to ``tick`` holds every
    robot's belief, the team map and the coverage series: 552 KB on a 300x300 map with 5
    robots). Lists inside an argument (paths) are shared from one state to the next and not
    counted; nor is the world, which every tick shares (``tick`` leaves it out)."""
    n = 0
    for a in args:
        if isinstance(a, np.ndarray):
            n += a.nbytes
        elif hasattr(a, "__dict__"):
            n += sum(v.nbytes for v in vars(a).values() if isinstance(v, np.ndarray))
    return n


class BackgroundRecorder:
    """Runs a recorder's hooks on its own thread, in order, so that logging stays off the
    node's critical path (a lockstep world spends much of each tick waiting on the network;
    the logging thread uses those gaps). The node hands over snapshots it never mutates
    again (engine states are copied on every step and commit). ``close()`` drains the
    queue, then closes the inner recorder.

    The queue is bounded by items (``max_queue``) and by the bytes they hold (``max_bytes``,
    :func:`held_bytes`): a hook call that would pass either waits until the recorder has
    caught up (one item alone is always let in). Nothing is dropped, so the recording stays
    whole; a node whose recorder falls that far behind is slowed to its pace instead, said
    once at WARNING, with ``waits`` and ``waited_s`` counting it. The items alone bounded
    nothing that matters: 4096 world ticks of a 300x300 map are 2.2 GB. A call that waits for
    room when the recorder is closed (from another thread), or whose thread died (a hook raised
    past ``Exception``), is let go and dropped, as is any call after: nothing would record it."""

    _STOP = object()

    def __init__(self, inner, max_queue: int = 4096, max_bytes: int | None = MAX_QUEUE_BYTES):
        import collections
        import threading

        self.inner = inner
        self.max_queue = int(max_queue)
        self.max_bytes = None if max_bytes is None else int(max_bytes)
        """None: bounded by items alone (as before the byte bound; benchmarks compare the two)."""
        self._q: collections.deque = collections.deque()
        self._bytes = 0
        """Bytes the queued items hold (:func:`held_bytes`)."""
        self.peak_bytes = 0
        """The most bytes the queue has held at once."""
        self.waits = 0
        """Hook calls that had to wait for the recorder to catch up."""
        self.waited_s = 0.0
        """Seconds the node spent in those waits."""
        self._cv = threading.Condition()
        self._gone = False
        """The recorder thread has ended (after the stop, or a hook raised past ``Exception``)."""
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self.failed = 0
        """Hook calls that raised (a full disk fails every one of them: said once, not each time)."""

    def _run(self) -> None:
        try:
            self._drain()
        finally:  # stopped, or died (a hook raised past Exception): a node waiting for room is let go
            with self._cv:
                self._gone = True
                self._cv.notify_all()

    def _drain(self) -> None:
        while True:
            with self._cv:
                while not self._q:
                    self._cv.wait()
                item, size = self._q[0]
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
            finally:
                del item, args  # what the item held is freed before its bytes are given back
                with self._cv:
                    self._q.popleft()
                    self._bytes -= size
                    self._cv.notify_all()

    def _full(self, size: int) -> bool:
        over = self.max_bytes is not None and self._bytes + size > self.max_bytes
        return bool(self._q) and (len(self._q) >= self.max_queue or over)

    def _enqueue(self, item, size: int) -> None:
        with self._cv:
            if self._full(size) and not self._gone:  # far behind: wait for the recorder, so that memory stays bounded
                self.waits += 1
                if self.waits == 1:
                    log.warning("recording: the recorder is %d items and %.0f MB behind; this node waits for it "
                                "(the run slows down, the recording stays whole)", len(self._q), self._bytes / 2**20)
                t0 = time.perf_counter()
                while self._full(size) and not self._gone:
                    self._cv.wait()
                self.waited_s += time.perf_counter() - t0
            if self._gone or self._closed:  # nothing would record it (closed meanwhile, or the thread died)
                return
            self._q.append((item, size))
            self._bytes += size
            self.peak_bytes = max(self.peak_bytes, self._bytes)
            self._cv.notify_all()

    def _put(self, name: str, *args, held: int | None = None) -> None:
        if not self._closed:
            self._enqueue((name, args), held_bytes(args) if held is None else held)

    def tick(self, st, world, hops_matrix=None) -> None:
        hm = None if hops_matrix is None else np.array(hops_matrix)
        self._put("tick", st, world, hm, held=held_bytes((st, hm)))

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
        with self._cv:  # the stop goes in whatever the queue holds: close() drains, never waits to enqueue
            self._closed = True
            self._q.append((self._STOP, 0))
            self._cv.notify_all()
        self._thread.join(timeout=60)
        if self.waits:
            log.info("recording: this node waited %d times, %.2f s in all, for its recorder (at most %.0f MB queued)",
                     self.waits, self.waited_s, self.peak_bytes / 2**20)
        self.inner.close()
