"""Run ids, run folders and ``latest.json``: how client commands find the live run.

Layout under the runs root (``runs/`` by default; ``$SWARM_RUNS_DIR`` or ``--out`` change it)::

    runs/
      latest.json            {"run", "connect", "started", "pids": {"launcher", "world", "robot-0", ...}}
      <run>/
        world.log            stdout + stderr of each process
        robot-0.log ...
        metrics.json         the world node's final metrics
        run.json             what the launcher started and how each process ended

A run id is ``YYYYmmdd-HHMMSS-<4 hex>`` (valid in a Zenoh key: see :mod:`swarm.keys`).
Every JSON file here is written atomically (a temporary file in the same folder, then
``os.replace``), so a reader never sees half a file.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import secrets
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.keys import validate_run
from worldsim.errors import InputError

ENV_RUNS_DIR = "SWARM_RUNS_DIR"
DEFAULT_RUNS_DIR = "runs"
LATEST = "latest.json"

MAX_PID = (1 << 31) - 1
"""Largest pid a record may hold (a pid_t; Linux's own limit is 2**22)."""
NO_LIVE_RUN = "no live run found: start one with `swarm launch` or pass --connect/--run"


def runs_root(path: str | os.PathLike[str] | None = None) -> Path:
    """The runs root: ``path`` if given, else ``$SWARM_RUNS_DIR``, else ``./runs``."""
    if path is not None:
        return Path(path)
    return Path(os.environ.get(ENV_RUNS_DIR) or DEFAULT_RUNS_DIR)


def new_run_id(now: _dt.datetime | None = None, suffix: str | None = None) -> str:
    """``YYYYmmdd-HHMMSS-<4 hex>`` (local time; ``suffix`` fixes the hex part in tests)."""
    stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    return validate_run(f"{stamp}-{suffix if suffix is not None else secrets.token_hex(2)}")


def now_iso() -> str:
    """The current time, ISO 8601 with the UTC offset, to the second."""
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def write_json_atomic(path: str | os.PathLike[str], payload: Any) -> Path:
    """Write ``payload`` as JSON to ``path`` atomically (tmp file + ``os.replace``), readable by
    its owner only, as the run's files have always been."""
    from worldsim.errors import replace_atomically

    p = Path(path)
    text = (json.dumps(payload, indent=2) + "\n").encode()
    replace_atomically(p, lambda f: f.write(text), mode=0o600)
    return p


def read_json(path: str | os.PathLike[str]) -> Any | None:
    """The JSON in ``path``, or None if it is missing or not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class RunDir:
    """The folder of one run: ``<root>/<run>/``."""

    root: Path
    run: str

    def __post_init__(self) -> None:
        validate_run(self.run)
        object.__setattr__(self, "root", Path(self.root))

    @property
    def path(self) -> Path:
        return self.root / self.run

    def log(self, name: str) -> Path:
        """``<run>/<name>.log`` (``world``, ``robot-3``...)."""
        return self.path / f"{name}.log"

    @property
    def metrics_json(self) -> Path:
        return self.path / "metrics.json"

    @property
    def run_json(self) -> Path:
        return self.path / "run.json"

    @property
    def rrd(self) -> Path:
        return self.path / f"{self.run}.rrd"

    def create(self) -> Path:
        """Make the folder; :class:`InputError` if it already holds files (no clobbering)."""
        p = self.path
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise InputError(f"run folder {p} already exists: pick another --run or remove it")
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create run folder {p}: {exc.strerror}; pass another --out") from None
        return p


@dataclass(frozen=True)
class LatestRun:
    """The content of ``latest.json``."""

    run: str
    connect: str
    started: str
    pids: dict[str, int] = field(default_factory=dict)
    ended: str | None = None
    exit_code: int | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"run": self.run, "connect": self.connect, "started": self.started,
                             "pids": dict(self.pids)}
        if self.ended is not None:
            d["ended"] = self.ended
            d["exit_code"] = self.exit_code
        return d

    @classmethod
    def from_dict(cls, d: Any) -> LatestRun | None:
        if not isinstance(d, dict):
            return None
        run, connect, started = d.get("run"), d.get("connect"), d.get("started", "")
        pids = d.get("pids", {})
        if not isinstance(run, str) or not isinstance(connect, str) or not isinstance(pids, dict):
            return None
        clean = {str(k): v for k, v in pids.items()
                 if isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_PID}
        if "launcher" in pids and "launcher" not in clean:
            clean["launcher"] = -1  # a launcher pid that is no pid: no launcher runs it
        ended = d.get("ended")
        code = d.get("exit_code")
        return cls(run, connect, str(started), clean,
                   ended if isinstance(ended, str) else None,
                   code if isinstance(code, int) else None)

    @property
    def live(self) -> bool:
        """Not marked ended, and its launcher (if recorded) is still running."""
        if self.ended is not None:
            return False
        pid = self.pids.get("launcher")
        return pid is None or pid_alive(pid)


def pid_alive(pid: int) -> bool:
    """Whether a process with ``pid`` exists (a zombie counts as alive)."""
    if not 0 < pid <= MAX_PID:
        return False
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):
        return False
    except PermissionError:
        return True
    return True


def write_latest(root: Path, latest: LatestRun) -> Path:
    return write_json_atomic(Path(root) / LATEST, latest.to_dict())


def read_latest(root: Path) -> LatestRun | None:
    return LatestRun.from_dict(read_json(Path(root) / LATEST))


def mark_latest_ended(root: Path, run: str, exit_code: int) -> None:
    """Mark ``latest.json`` ended, if it still describes ``run`` (a newer launch wins)."""
    latest = read_latest(root)
    if latest is None or latest.run != run:
        return
    write_latest(root, LatestRun(latest.run, latest.connect, latest.started, latest.pids,
                                 now_iso(), exit_code))


class NoLiveRun(Exception):
    """No run to talk to: the message is one line for the user."""


def resolve_target(run: str | None, connect: str | None, root: Path | None = None) -> tuple[str, str]:
    """``(run, connect)`` for a client command: the flags, completed from ``latest.json``.

    Raises :class:`NoLiveRun` when a value is missing and no live run is recorded, and
    :class:`InputError` for a malformed ``--run`` or ``--connect``, or a ``root`` given that
    is no folder.
    """
    from swarm.transport import validate_endpoint

    if run is not None:
        validate_run(run)
    if connect is not None:
        validate_endpoint(connect)
    if run is not None and connect is not None:
        return run, connect
    if root is not None and Path(root).exists() and not Path(root).is_dir():
        raise InputError(f"runs folder {str(root)!r} is a file; pass the folder `swarm launch --out` wrote to")
    if root is not None and not Path(root).exists():
        raise InputError(f"runs folder {str(root)!r} does not exist: nothing was launched there; pass the folder "
                         "`swarm launch --out` wrote to, or --run and --connect")
    latest = read_latest(runs_root(root))
    if latest is None and (runs_root(root) / LATEST).exists():
        raise InputError(f"{runs_root(root) / LATEST} is not a run record (corrupt?): pass --run and --connect, "
                        "or start a run with swarm launch")
    live = latest is not None and latest.live
    if run is not None and not (live and run == latest.run):
        raise _not_live(run, runs_root(root), latest.run if live else None)
    if not live:
        raise NoLiveRun(NO_LIVE_RUN if latest is not None else no_record_here(runs_root(root)))
    return (run or latest.run), (connect or latest.connect)


def no_record_here(root: Path) -> str:
    """Why no run is live when ``root`` has no ``latest.json`` at all: most often a client
    command run from another folder (a new terminal) than the launch, whose ``./runs`` it reads."""
    record = (Path(root) / LATEST).absolute()
    return (f"no live run found: there is no {record}; start one with `swarm launch`, or run this "
            "from the folder it was started in (or pass --runs-dir), or pass --connect/--run")


def _runs_by_age(root: Path) -> list[str]:
    """The runs under ``root`` (folders with a ``run.json``), the latest first."""
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        with contextlib.suppress(OSError):
            found.append(((p / "run.json").stat().st_mtime, p.name))
    return [name for _, name in sorted(found, reverse=True)]


def _not_live(run: str, root: Path, live: str | None) -> Exception:
    """Why ``--run run`` (without ``--connect``) names no run to talk to: a run this root never
    had is the user's to fix (InputError, exit 2); one that ended, or another run being the
    live one, is a :class:`NoLiveRun`."""
    folder = root / run
    info: dict = {}
    with contextlib.suppress(OSError, ValueError):
        info = json.loads((folder / "run.json").read_text())
    if not folder.is_dir():
        # the latest runs first (by their record's time: a run id is any name), and how many
        # there are: the last five ids in name order read as the whole list, the newest left out
        known = _runs_by_age(root)
        listed = ", ".join(known[:5]) + (f"; the latest 5 of {len(known)}" if len(known) > 5 else "")
        there = f" (the live run is {live})" if live else f" (runs there: {listed})" if known else ""
        return InputError(f"no run {run!r} in {root}{there}: check --run, or pass --connect for a run launched "
                          "from another folder")
    if isinstance(info, dict) and info.get("ended"):
        code = info.get("exit_code")
        parts = folder / "parts"
        recorded = (folder / f"{folder.name}.rrd").is_file() or (
            parts.is_dir() and any(p.stat().st_size for p in [*parts.glob("*.rrd"), *parts.glob("*.tape")]))
        return NoLiveRun(f"run {run!r} has ended ({info['ended']}, exit code {code}): nothing to ask"
                         + (f"; `swarm view {shlex.quote(str(folder))}` opens its recording" if recorded else " (it kept no recording)"))
    if live:
        return NoLiveRun(f"run {run!r} is not the live run ({live}): pass --connect for it")
    return NoLiveRun(f"run {run!r} is not live (its launcher is gone): pass --connect if it runs elsewhere")
