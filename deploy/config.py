"""Run configuration: one TOML file for every setting, overridden by CLI flags.

```toml
map = "maze"         # generator name, "std", "train:K" / "test:K", or a map file
size = 60            # side of a generated map in cells (not for std or map files)
seed = 0
decider = "greedy-conn"   # baseline name or a policy file (.pt / .onnx)

[episode]            # worldsim.config.EpisodeConfig
n_robots = 5
pacing = "all"
[episode.comm]
rho = 25.0
[episode.sensor]
range = 10.0

[robots.2]           # per-robot overrides
policy = "a.onnx"
```
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from worldsim.config import EpisodeConfig, config_from_dict
from worldsim.errors import InputError

MAX_SEED = 2**63 - 1
"""Seeds travel in int64 message fields (``WorldInfo.seed``)."""

def check_seed_arg(seed: int, flag: str = "--seed", last: int = 0) -> None:
    """``seed`` in 0..MAX_SEED, as every command takes it (``last``: the largest offset the
    command adds, eval's episode k running seed + k): the range of ``swarm sim`` and
    ``swarm launch``, whose seeds travel in int64 message fields. (A trainer derives its
    episodes' seeds from it, and those may be larger: they never travel.)"""
    top = MAX_SEED - last
    if not 0 <= seed <= top:
        more = f" (its episodes run seeds up to {flag} + {last})" if last else ""
        raise InputError(f"{flag} must be in 0..{top}{more}, got {seed}")


MAX_WAIT_S = 3600.0
"""The longest a node waits for another (a join, a start-up) before it gives up."""
MAX_RATE_HZ = 1e6
"""The fastest realtime clock, a microsecond's tick (a world falls behind one far slower: then it
ticks as fast as it can, and says so); the slowest is one tick per MAX_WAIT_S."""

_TOP_KEYS = {"map", "size", "seed", "decider", "episode", "robots", "runtime"}


@dataclass(frozen=True)
class RuntimeConfig:
    """The ``[runtime]`` table: how the world node runs the episode (``swarm world`` and
    ``swarm launch`` flags of the same names override it)."""

    mode: str = "lockstep"
    """'lockstep' (deterministic) or 'realtime'."""
    rate: float = 10.0
    """Ticks per second in realtime mode, in [1 / MAX_WAIT_S, MAX_RATE_HZ]."""
    ready_timeout: float = 60.0
    """Seconds the world waits for every robot's liveliness token, in (0, MAX_WAIT_S]."""
    lost_timeout: float = 60.0
    """Realtime: seconds a world with every robot lost waits for one to rejoin before the run
    fails, in [0, MAX_WAIT_S]; 0 waits to the tick cap. (Lockstep fails at once.)"""
    loss: float = 0.0
    """Radio: per-hop datagram loss probability in [0, 1)."""
    latency_ticks: int = 0
    """Radio: ticks of delay per hop."""
    latency_ms: float = 0.0
    """Radio: milliseconds of delay per hop (realtime)."""
    bitrate: int = 0
    """Radio: body bytes one robot may send per tick (0 = no cap)."""

    def validate(self, where: str = "runtime") -> None:
        import math

        if self.mode not in ("lockstep", "realtime"):
            raise InputError(f"{where}.mode {self.mode!r}: use 'lockstep' or 'realtime'")
        for name in ("rate", "ready_timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{where}.{name} must be a finite number > 0, got {v!r}")
        if not 1.0 / MAX_WAIT_S <= self.rate <= MAX_RATE_HZ:  # 1e-300 Hz was a clock that never ticked
            raise InputError(f"{where}.rate must be in [{1.0 / MAX_WAIT_S:.6g}, {MAX_RATE_HZ:g}] ticks per second "
                             f"(one an hour to one a microsecond), got {self.rate!r}")
        if self.ready_timeout > MAX_WAIT_S:  # as --start-timeout and --join-timeout: a typo waited for days
            raise InputError(f"{where}.ready_timeout must be a number of seconds in (0, {MAX_WAIT_S:g}], "
                             f"got {self.ready_timeout!r}")
        if not (math.isfinite(self.lost_timeout) and 0.0 <= self.lost_timeout <= MAX_WAIT_S):
            raise InputError(f"{where}.lost_timeout must be a number of seconds in [0, {MAX_WAIT_S:g}] (0: wait to "
                             f"the tick cap), got {self.lost_timeout!r}")
        if not 0.0 <= self.loss < 1.0:
            raise InputError(f"{where}.loss must be a probability in [0, 1), got {self.loss!r}")
        for name in ("latency_ticks", "bitrate"):
            if getattr(self, name) < 0:
                raise InputError(f"{where}.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.latency_ms) and self.latency_ms >= 0):
            raise InputError(f"{where}.latency_ms must be a finite number >= 0, got {self.latency_ms!r}")


@dataclass(frozen=True)
class RunConfig:
    map: str = "std"
    """Map spec: a generator name, 'train:K' / 'test:K', or a map file."""
    size: int | None = None
    """Side of a generated map in cells; None = the generator's default (100)."""
    seed: int = 0
    decider: str = ""
    """Follower decider for every robot: a baseline name or a policy file; '' = the default."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    robot_policies: dict[int, str] = field(default_factory=dict)
    """Per-robot decider overrides (robot id -> baseline name or policy file)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """How the world node runs it (``[runtime]``)."""
    runtime_keys: frozenset[str] = frozenset()
    """The keys the config's ``[runtime]`` table set (a value equal to the default included)."""

    def decider_for(self, robot: int) -> str:
        return self.robot_policies.get(robot, self.decider)


def load_toml(path: str | Path) -> dict[str, Any]:
    import tomllib  # here: every node imports this module, and only a --config reads TOML

    if str(path) == "":
        raise InputError("--config '' is an empty path; pass a TOML file, or leave --config out")
    p = Path(path)
    if p.is_dir():
        raise InputError(f"config file '{p}' is a folder; pass a TOML file")
    if p.exists() and not p.is_file():
        raise InputError(f"config file '{p}' is not a regular file; pass a TOML file")
    if not p.is_file():
        raise InputError(f"config file '{p}' not found; pass an existing TOML file")
    try:
        text = p.read_text()
    except UnicodeDecodeError as exc:
        raise InputError(f"config file '{p}' is not valid TOML ({exc.reason} at byte {exc.start}); "
                         "save it as UTF-8 text") from None
    except OSError as exc:
        raise InputError(f"config file '{p}' cannot be read ({exc.strerror or type(exc).__name__}); "
                         "check its permissions, or pass another file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"config file '{p}' is not valid TOML ({msg}); fix the syntax") from None


def split_bare(spec: str) -> str:
    """A decider or map spec without its ``shield:`` prefix."""
    return spec[7:] if spec.startswith("shield:") else spec


def home(spec: str) -> str:
    """``spec`` (a path, or a decider spec ``[shield:]PATH``) with a leading ``~`` or ``~user``
    as the home folder, as a shell reads it where it expands one. No shell reads a config, nor
    expands ``~`` after ``=`` in ``--out=~/runs`` or ``--policy 2=~/p.onnx``: every path flag
    takes it here. ``~nobody`` (no such user) stays as written (not found, and said)."""
    bare = split_bare(spec)
    if not bare.startswith("~"):
        return spec
    full = os.path.expanduser(bare)
    return spec if full == bare else spec[: len(spec) - len(bare)] + full


def _near(spec: str, base: Path | None) -> str:
    """A config file's relative policy or map path: next to the file when it is there, else
    as written (relative to the current folder). Names (``std``, ``greedy-conn``) stay. A
    leading ``~`` is the home folder, as a shell would read it (:func:`home`)."""
    if base is None or not spec:
        return spec
    prefix, bare = ("shield:", spec[7:]) if spec.startswith("shield:") else ("", spec)
    if bare.startswith("~"):
        return home(spec)
    if Path(bare).is_absolute() or not Path(bare).suffix:
        return spec
    near = base / bare
    return prefix + str(near) if near.is_file() else spec


def run_config_from_dict(data: dict[str, Any], where: str = "config", base: Path | None = None) -> RunConfig:
    """``base``: the config file's folder, against which relative policy and map paths are
    looked up first (see :func:`_near`)."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise InputError(f"unknown key {sorted(unknown)[0]!r} in {where}; known keys: {', '.join(sorted(_TOP_KEYS))}")
    cfg = RunConfig()
    kw: dict[str, Any] = {}
    if "map" in data:
        if not isinstance(data["map"], str) or not data["map"]:
            raise InputError(f"{where}.map must be a non-empty string, e.g. \"std\"")
        kw["map"] = _near(data["map"], base)
    if "size" in data:
        from worldsim.maps import MAX_SIDE, MIN_SIDE

        if not isinstance(data["size"], int) or isinstance(data["size"], bool) or not MIN_SIDE <= data["size"] <= MAX_SIDE:
            raise InputError(f"{where}.size must be an integer in {MIN_SIDE}..{MAX_SIDE} (a generated map's side in "
                             f"cells), got {data['size']!r}")
        kw["size"] = data["size"]
    if "seed" in data:
        if not isinstance(data["seed"], int) or isinstance(data["seed"], bool) or not 0 <= data["seed"] <= MAX_SEED:
            raise InputError(f"{where}.seed must be an integer in 0..{MAX_SEED}, got {data['seed']!r}")
        kw["seed"] = data["seed"]
    if "decider" in data:
        if not isinstance(data["decider"], str):
            raise InputError(f"{where}.decider must be a string (a baseline name or a policy file)")
        if not data["decider"].strip():  # as [robots.N] policy: sim ran the default, launch's world refused it
            raise InputError(f"{where}.decider is empty; name a baseline, a policy file or default (the shipped "
                             "policy), or drop the line")
        kw["decider"] = _near(data["decider"], base)
    if "episode" in data:
        kw["episode"] = ep = config_from_dict(EpisodeConfig, data["episode"], f"{where}.episode")
        try:  # a bad value here is the file's to fix (its message may name the flag for it)
            ep.validate()
        except InputError as exc:
            raise InputError(f"{where}.episode: {str(exc).split('; pass e.g.')[0]}") from None
    if "robots" in data:
        robots = data["robots"]
        if not isinstance(robots, dict):
            raise InputError(f"{where}.robots must be a table of [robots.N] tables")
        pol: dict[int, str] = {}
        seen: dict[int, str] = {}
        for key, table in robots.items():
            if not (str(key).isascii() and str(key).isdigit()):
                raise InputError(f"{where}.robots.{key}: robot ids are integers, e.g. [robots.2]")
            if not isinstance(table, dict) or set(table) - {"policy"}:  # a typo named, as the other tables do
                other = f": unknown key {sorted(set(table) - {'policy'})[0]!r}" if isinstance(table, dict) else ""
                raise InputError(f"{where}.robots.{key} takes only 'policy = \"file.onnx\"'{other}")
            if int(key) in seen:
                raise InputError(f"{where}.robots: [robots.{seen[int(key)]}] and [robots.{key}] both name robot "
                                 f"{int(key)}; keep one")
            seen[int(key)] = str(key)
            if "policy" in table:
                if not isinstance(table["policy"], str):
                    raise InputError(f"{where}.robots.{key}.policy must be a string")
                if not table["policy"].strip():  # as --policy N= is: sim ran the default, launch greedy-conn
                    raise InputError(f"{where}.robots.{key}.policy is empty; name a policy file or a decider, or drop "
                                     f"the [robots.{key}] table (the robot then runs 'decider')")
                pol[int(key)] = _near(table["policy"], base)
        kw["robot_policies"] = pol
    if "runtime" in data:
        kw["runtime"] = config_from_dict(RuntimeConfig, data["runtime"], f"{where}.runtime")
        kw["runtime"].validate(f"{where}.runtime")
        kw["runtime_keys"] = frozenset(data["runtime"])
    return replace(cfg, **kw)


def parse_policy_overrides(items: list[str] | None, n_robots: int | None = None) -> dict[int, str]:
    """``--policy 2=a.onnx --policy 3=b.pt`` (or ``--policy all.onnx`` for every follower,
    returned under key -1). ``K=PATH`` needs K in digits 0-9; text before an ``=`` that is no
    robot id is a bare PATH only when that file exists (``runs/lr=1e-3/best.onnx``: a folder
    name may hold ``=``), else refused, naming the form (``my=p.onnx`` is a typo far more often
    than a file). ``n_robots``: the team, for the ids the error names. A ``~`` after the
    ``=`` is the home folder (see :func:`home`)."""
    out: dict[int, str] = {}
    ids = f"1..{n_robots - 1}" if n_robots is not None and n_robots > 1 else "1..N-1"
    form = f"give K=PATH with K a follower's id, {ids} (robot 0 is the leader), e.g. --policy 2=a.onnx"
    for item in items or []:
        rid, sep, path = item.partition("=")
        if sep and rid.strip().isascii() and rid.strip().isdigit():
            key, path, what = int(rid), home(path), f"robot {int(rid)}"
            if not path.strip():  # '2=' or '2= ' (an unset shell variable) ran the default policy unasked
                raise InputError(f"--policy {item!r} names no policy for robot {key}; {form.replace('2=', f'{key}=')} "
                                 f"(or {key}=default, the shipped policy)")
        elif sep and not Path(split_bare(home(item))).is_file():
            before = f"{rid!r} before '=' is no robot id" if rid.strip() else "nothing before '='"
            raise InputError(f"--policy {item!r}: {before}; {form}, or a bare PATH for every follower (no file "
                             f"{item!r} exists)")
        else:
            key, path, what = -1, home(item), "every follower"
        if not path.strip():  # '' or ' ' (an unset shell variable) ran the default policy unasked
            raise InputError(f"--policy {item!r} names no policy; give a policy file or a decider, e.g. --policy "
                             "2=a.onnx (or default, the shipped policy)")
        if key in out:
            raise InputError(f"--policy is given twice for {what} ({out[key]!r} and {path!r}); give one")
        out[key] = path
    return out


def check_robot_ids(cfg: RunConfig, named_by: dict[int, str] | None = None) -> None:
    """Every robot a policy is given to is a follower of the team. ``named_by``: where each
    robot's policy was given (``--policy 4=...``, ``[robots.4] in config 'run.toml'``), for the
    error, which then says what to change."""
    n = cfg.episode.n_robots
    for rid in cfg.robot_policies:
        if not 0 <= rid < n:
            where = f" ({named_by[rid]})" if named_by and rid in named_by else ""
            fix = f"give it to a follower 1..{n - 1}, or " if n > 1 else ""
            raise InputError(f"policy override for robot {rid}{where}, but the team has robots 0..{n - 1}; "
                             f"{fix}make the team larger (--robots {rid + 1} or more)")
        if rid == 0:
            raise InputError("a policy for robot 0, but robot 0 is the leader: it explores greedily and runs no "
                             f"policy; give it to a follower 1..{n - 1}")
