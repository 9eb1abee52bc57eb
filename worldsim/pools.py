"""A process pool whose workers leave Ctrl-C to their parent (``swarm bench paper``,
``swarm train mcts``): a Ctrl-C in a terminal reaches the whole process group, workers too,
and the parent, not each worker, must end the run, in one line."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Callable, Iterator
from multiprocessing.context import SpawnContext, SpawnProcess
from typing import Any


def spawn_pool(workers: int, initializer: Callable[[], None] | None = None, start_method: str = "spawn") -> Any:
    """A ``multiprocessing`` pool of ``workers`` processes that ignore SIGINT from their start.

    With spawn, each worker is launched while this process ignores SIGINT, so it inherits it
    ignored (an ignored signal stays ignored across exec, and Python then installs no
    KeyboardInterrupt). An initializer that ignores it leaves a window while a worker
    imports, in which a Ctrl-C printed the worker's traceback (seen in `swarm train mcts`).
    The parent ignores SIGINT only while it launches a worker (a few ms each); a Ctrl-C in
    the rest of the pool's start (about 0.4 s on a loaded 2-core host) is held until the pool
    is up, which is then ended before KeyboardInterrupt is raised (a pool left half-built
    by one kept a worker that failed on its unlinked semaphores, with a traceback).
    ``initializer`` runs in each worker, after ignoring SIGINT again."""
    if start_method != "spawn" or threading.current_thread() is not threading.main_thread():
        return mp.get_context(start_method).Pool(workers, initializer=_Ignoring(initializer))
    held: list[int] = []
    # SIGTERM too where it is taken as Ctrl-C (the CLI's commands): raised inside Pool() it left a
    # half-built pool whose worker printed "EOFError: Ran out of input"
    sigs = [signal.SIGINT] + ([signal.SIGTERM] if signal.getsignal(signal.SIGTERM) is _raise_interrupt else [])
    was = {sig: signal.signal(sig, lambda signum, frame: held.append(signum)) for sig in sigs}
    try:
        pool = _QuietSpawn().Pool(workers, initializer=_Ignoring(initializer))
    finally:
        for sig, handler in was.items():
            signal.signal(sig, handler)
    if held:
        end_pool(pool, stopped=True)
        _act_as(was[held[0]], held[0], None)  # KeyboardInterrupt, as the handler held back raises it
        raise KeyboardInterrupt
    return pool


class _QuietProcess(SpawnProcess):
    @staticmethod
    def _Popen(process_obj: Any) -> Any:
        main = threading.current_thread() is threading.main_thread()  # a respawn comes from the pool's thread
        was = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            return SpawnProcess._Popen(process_obj)
        finally:
            if main:
                signal.signal(signal.SIGINT, was)


class _QuietSpawn(SpawnContext):
    Process = _QuietProcess


class _Ignoring:
    """The worker's initializer: SIGINT ignored (again: a worker the pool respawned from its
    own thread started with it at its default), the worker in a process group of its own and
    killed when its parent dies (Linux), then ``inner``. A class, so spawn pickles it.

    Its own group: a signal sent to the command's whole group (``timeout``, a CI runner's
    cancel: SIGTERM to the group) does not reach the workers; only the parent ends them
    (``Pool.terminate``, after it holds the task queue's lock). With the group's SIGTERM
    reaching the workers, the parent's ``terminate`` sometimes waited for good (about 1 in 5
    such stops of `swarm bench paper` and `swarm train mcts`; most likely a worker killed
    while it held that lock, reading its next task). Out of the group, a worker would outlive a parent killed
    outright (SIGKILL to the group): so it gets SIGKILL when its parent dies (a worker holds
    both ends of its task pipe, so it would never read an end of it)."""

    def __init__(self, inner: Callable[[], None] | None) -> None:
        self.inner = inner
        self.parent = os.getpid()

    def __call__(self) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if _dies_with(self.parent):  # else it stays in the group, which ends it with the parent
            with contextlib.suppress(OSError):
                os.setpgid(0, 0)
        if self.inner is not None:
            self.inner()


def _dies_with(parent: int) -> bool:
    """SIGKILL to this process when ``parent`` dies (Linux ``PR_SET_PDEATHSIG``); if it has
    died already, exit now. False where that cannot be set."""
    import ctypes

    try:
        ok = ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL)) == 0  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        ok = False
    if ok and os.getppid() != parent:
        os._exit(1)
    return ok


def dying_with_me(then: Callable[[], None] | None = None) -> Callable[[], None]:
    """A ``preexec_fn`` for a child of this process (a bench's world and robots, started in
    sessions of their own): SIGKILL to it when this process dies, even by SIGKILL (Linux; a
    timeout that kills a bench left them running), then ``then``."""
    parent = os.getpid()

    def child() -> None:
        _dies_with(parent)
        if then is not None:
            then()

    return child


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM for the block (a training round's commit: its checkpoint, log
    and state written together), then act on one that came as the handler held back would
    (Ctrl-C's raises KeyboardInterrupt) once the block is done; if the block fails meanwhile,
    KeyboardInterrupt from its error. A stop that landed between the files left a folder
    ``--resume`` refused. One handler forwards for both signals, so a signal during the swap
    of handlers, or a second one while they are put back, reaches the handler it was meant
    for. Off the main thread, where handlers cannot be set, the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[int] = []
    holding = True
    previous: dict[int, Any] = {}

    def forward(signum: int, frame: Any) -> None:
        if holding:
            got.append(signum)
        else:
            _act_as(previous.get(signum, signal.SIG_DFL), signum, frame)

    def put_back() -> None:
        nonlocal holding
        holding = False  # from here ``forward`` acts at once: a handler left to it is no worse
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)

    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.getsignal(sig)
            signal.signal(sig, forward)
        yield
    except BaseException as exc:
        put_back()
        if got and signal.getsignal(signal.SIGTERM) is _raise_interrupt:
            signal.signal(signal.SIGTERM, _stop_under_way)  # the stop is under way, as _raise_interrupt would say
        if got and not isinstance(exc, KeyboardInterrupt):
            raise KeyboardInterrupt from exc  # the stop asked for, not the error it interrupted
        raise
    put_back()
    if got:
        _act_as(previous[got[0]], got[0], None)


def end_pool(pool: Any, stopped: bool) -> None:
    """Close ``pool`` and wait for its workers, or (``stopped``: after a Ctrl-C, SIGTERM or an
    error) terminate them, with Ctrl-C and SIGTERM held meanwhile (:func:`interrupts_held`;
    one that came is acted on after). A second stop inside ``Pool.terminate`` left it with the
    task queue's lock taken, so its workers could take no task, its task thread waited to put
    one and the join waited for good: ``timeout`` sends SIGTERM twice, to the command and to
    its group (`swarm bench paper`, 1 stop in 3 or so)."""
    with interrupts_held():
        if stopped:
            pool.terminate()
        else:
            pool.close()
        pool.join()


def _act_as(handler: Any, signum: int, frame: Any) -> None:
    """What ``handler`` (a previous signal disposition) does with ``signum``."""
    if callable(handler):
        handler(signum, frame)
    elif handler in (signal.SIG_DFL, None):
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)


_INTERRUPTS = [0, 0]
"""How many Ctrl-Cs (and SIGTERMs taken as one) :func:`noting_ctrl_c` and the SIGTERM handler
have raised in this process, and how many of them :func:`raised_by_interrupt` has taken for
an error already."""


def interrupt_count() -> int:
    """A mark for :func:`raised_by_interrupt`."""
    return _INTERRUPTS[0]


def raised_by_interrupt(exc: BaseException, since: int | None = None) -> bool:
    """Whether ``exc`` is a Ctrl-C (or SIGTERM taken as one) or came from one: raised from it,
    or (given the mark ``since`` of :func:`interrupt_count`) raised after one came since. A library
    may replace the KeyboardInterrupt raised inside it with its own error and no trace of it:
    numpy's row-wise ``unique`` gave "TypeError: Cannot compare structured arrays" (1 stop in
    150 in ``swarm eval``), onnxruntime's import an ImportError.

    An interrupt explains one error: once taken for one (``swarm eval``'s loop, which keeps
    its episodes and goes on to print them), it no longer covers an error raised after it (a
    full disk under that table was "interrupted", the table lost with no word of why)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            _INTERRUPTS[1] = _INTERRUPTS[0]
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    if since is not None and _INTERRUPTS[0] > max(since, _INTERRUPTS[1]):
        _INTERRUPTS[1] = _INTERRUPTS[0]
        return True
    return False


def noting_ctrl_c(signum: int, frame: Any) -> None:
    """Python's own Ctrl-C handler (KeyboardInterrupt), counted for :func:`raised_by_interrupt`."""
    _INTERRUPTS[0] += 1
    signal.default_int_handler(signum, frame)


def sigterm_as_ctrl_c() -> Any:
    """From now on SIGTERM raises KeyboardInterrupt (the first; later ones are let go), so a
    run that has a pool ends as on Ctrl-C: the pool first, one line, exit 130. Returns the handler it replaced, for
    :func:`restore_sigterm` (None off the main thread, where nothing is changed)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    if signal.getsignal(signal.SIGTERM) in (_raise_interrupt, _stop_under_way):
        return None  # so already (the CLI set it before a command's own pool): restoring must not undo a stop
    return signal.signal(signal.SIGTERM, _raise_interrupt)


def restore_sigterm(previous: Any) -> None:
    """Put back the SIGTERM handler :func:`sigterm_as_ctrl_c` replaced."""
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, frame: Any) -> None:
    """SIGTERM as Ctrl-C, once: a second SIGTERM (``timeout`` sends one to the command and one
    to its group) finds the stop under way and is let go, rather than raised again before
    :func:`end_pool` holds it, inside the handler that is ending the pool."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _stop_under_way)
    _INTERRUPTS[0] += 1
    raise KeyboardInterrupt


def _stop_under_way(signum: int, frame: Any) -> None:
    """SIGTERM after the one :func:`_raise_interrupt` acted on: the process is stopping already."""
