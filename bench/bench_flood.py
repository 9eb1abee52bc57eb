"""A flooding robot: what one process that publishes as fast as it can does to a run.

Each trial starts a world node and ``--robots`` robot processes (``swarm world`` and
``swarm robot``, on a free loopback port), waits until the episode runs, then starts one more
process, the *flooder*, that joins as robot ``--flooder-id`` (an id the team has: robot 2's
keys, as a buggy or compromised robot of the team could; with the ACL no robot can publish on
another's keys) and publishes on that robot's ``radio/<id>/tx`` and ``body/<id>/cmd`` as fast
as it can until the episode ends:

* ``valid``: well-formed radio datagrams (small ``state`` bodies the robots accept);
* ``valid-batch``: radio batches of 16 such datagrams (as many as a batch holds);
* ``valid-big``: well-formed datagrams with a 0.5 MB body (60,000 cells of the map);
* ``malformed``: 100 random bytes;
* ``oversized``: a payload of 1 MB + 1 byte (over the message limit);
* ``none``: no flood (the baseline).

With ``--baseline`` (another checkout, e.g. a git worktree of the commit before a change),
every flood runs on both, interleaved, each in a run of its own.

It reads the world's JSON (ticks, wall time, ``behind_s``, CPU seconds, counters), its RSS
every 0.25 s (and its peak, VmHWM), the size of its log, and what the team's radio did: a
listener subscribes to robot 1's observations and to robot 0's radio batches and matches, per
tick, robot 1's state that reached robot 0 with the observation that made robot 1 send it
(``delay``: the time between the two, one clock; ``delivered``: the share of robot 1's ticks
whose state reached robot 0; in lockstep the states ride on robot 0's observation batches and
decision requests, held until its next one, so the delays are longer there by design). The
world's ``received`` counter and the flooder's ``sent`` differ: what is still queued on the
link when the episode ends is never taken.

    python bench/bench_flood.py [--mode realtime] [--floods none,valid,malformed,oversized]
                                [--ticks 150] [--rate 10] [--out reports/bench_flood]

Writes ``<out>.json`` and ``<out>.md``.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, end_by_pid, header_line, out_stem

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from swarm.keys import Keys  # noqa: E402
from swarm.messages import Datagram, RxBatch, decode, encode  # noqa: E402
from swarm.protocol import TX_BATCH_MAX, DecideReq, ObsBatch, RadioState, TickObs, TxBatch  # noqa: E402
from swarm.transport import client_config, loopback_endpoint, open_session  # noqa: E402
from worldsim.pools import dying_with_me  # noqa: E402

FLOODS = ("none", "valid", "valid-batch", "valid-big", "malformed", "oversized")


def _start(argv: list[str], log: Path, code: Path = REPO) -> subprocess.Popen:
    """``argv`` with the world and robots of the checkout ``code`` (its ``swarm`` package)."""
    env = {**os.environ, "PYTHONPATH": str(code)}
    with open(log, "w") as fh:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, cwd=code, env=env, preexec_fn=dying_with_me())


def _payloads(kind: str, rid: int, shape: tuple[int, int]) -> list[tuple[str, bytes]]:
    """(key leaf, payload) pairs the flooder sends in turn."""
    rng = np.random.default_rng(5)
    h, w = shape
    if kind in ("valid", "valid-big"):
        k = 60_000 if kind == "valid-big" else 4
        cells = np.stack([rng.integers(0, h, k), rng.integers(0, w, k)], axis=1).astype(np.int32)
        body = encode(RadioState(tick=1, robot=rid, path=cells[:1].copy(), cells=cells, codes=b"\x01" * k, full=b""))
        dgrams = [Datagram(src=rid, dst=-1, seq=s, tick=1, kind="state", body=body) for s in range(64)]
        return [("tx", encode(d)) for d in dgrams]
    if kind == "valid-batch":
        cells = np.array([[1, 1]], np.int32)
        body = encode(RadioState(tick=1, robot=rid, path=cells, cells=cells, codes=b"\x01", full=b""))
        return [("tx", encode(TxBatch(robot=rid, datagrams=tuple(
            Datagram(src=rid, dst=-1, seq=16 * b + s, tick=1, kind="state", body=body) for s in range(TX_BATCH_MAX)))))
            for b in range(16)]
    if kind == "malformed":
        r = random.Random(5)
        return [(leaf, r.randbytes(100)) for _ in range(64) for leaf in ("tx", "cmd")]
    if kind == "oversized":
        return [("tx", b"\x00" * ((1 << 20) + 1)), ("cmd", b"\x00" * ((1 << 20) + 1))]
    raise ValueError(kind)


def flooder(endpoint: str, run: str, rid: int, kind: str, h: int, w: int) -> None:
    """Publish ``kind`` on robot ``rid``'s keys as fast as the link takes it, until SIGTERM."""
    keys = Keys(run)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    sent = 0
    t0 = time.monotonic()
    with open_session(client_config([endpoint], connect_timeout_ms=20000)) as s:
        pubs = {leaf: s.declare_publisher(keys.robot_key(leaf, rid), congestion_control=zenoh.CongestionControl.BLOCK)
                for leaf in ("tx", "cmd")}
        items = [(pubs[leaf], p) for leaf, p in _payloads(kind, rid, (h, w))]
        nbytes = 0
        while not stop.is_set():
            for pub, p in items:
                pub.put(p)
            sent += len(items)
            nbytes += sum(len(p) for _, p in items)
        dt = time.monotonic() - t0
    print(json.dumps({"sent": sent, "bytes": nbytes, "seconds": dt}), flush=True)


class Listener:
    """Robot 1's observations and robot 0's radio batches, as they arrive (one clock)."""

    def __init__(self, session, keys: Keys) -> None:
        self.obs_at: dict[int, float] = {}  # tick -> when robot 1's observation of it arrived
        self.state_at: dict[int, float] = {}  # tick -> when robot 1's state of it reached robot 0
        self.lock = threading.Lock()
        self.subs = [session.declare_subscriber(keys.obs(1), self._obs),
                     session.declare_subscriber(keys.rx(0), self._rx),
                     session.declare_subscriber(keys.obs(0), self._riding)]

    def _obs(self, sample) -> None:
        now = time.monotonic()
        try:
            m = decode(sample.payload.to_bytes(), (TickObs, ObsBatch))
        except Exception:
            return
        for o in (m.obs if isinstance(m, ObsBatch) else (m,)):
            with self.lock:
                self.obs_at.setdefault(o.tick, now)

    def _rx(self, sample) -> None:
        now = time.monotonic()
        try:
            b = decode(sample.payload.to_bytes(), RxBatch)
        except Exception:
            return
        self._heard(b.datagrams, now)

    def _riding(self, sample) -> None:
        """Lockstep: what the medium holds for robot 0 rides on its observation batches and
        decision requests."""
        now = time.monotonic()
        try:
            m = decode(sample.payload.to_bytes(), (TickObs, ObsBatch, DecideReq))
        except Exception:
            return
        self._heard(getattr(m, "rx", ()), now)

    def _heard(self, datagrams, now: float) -> None:
        for d in datagrams:
            if d.src == 1 and d.kind == "state":
                with self.lock:
                    self.state_at.setdefault(d.tick, now)

    def summary(self) -> dict:
        with self.lock:
            ticks = sorted(self.obs_at)[:-3]  # the last ticks' states may go out after the end
            delays = [self.state_at[t] - self.obs_at[t] for t in ticks if t in self.state_at]
        q = statistics.quantiles(delays, n=20, method="inclusive") if len(delays) >= 2 else [float("nan")] * 19
        return {"ticks_seen": len(ticks), "delivered": len(delays) / max(1, len(ticks)),
                "delay_median_ms": 1e3 * statistics.median(delays) if delays else None,
                "delay_p95_ms": 1e3 * q[18], "delay_max_ms": 1e3 * max(delays) if delays else None}

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _status_kb(pid: int, field: str) -> int | None:
    try:
        m = re.search(rf"{field}:\s+(\d+)", Path(f"/proc/{pid}/status").read_text())
    except OSError:
        return None
    return int(m.group(1)) if m else None


def trial(a, kind: str, tmp: Path, code: Path = REPO) -> dict:
    ep = loopback_endpoint()
    run = f"flood-{kind}".replace("-big", "big")
    out = tmp / f"{kind}.json"
    swarm = [sys.executable, "-m", "swarm"]
    world = _start([*swarm, "world", "--map", a.map, "--robots", str(a.robots), "--seed", "0", "--mode", a.mode,
                            *(["--rate", str(a.rate)] if a.mode == "realtime" else []), "--max-ticks", str(a.ticks), "--decider", "greedy-conn",
                            "--run", run, "--listen", ep, "--json", str(out), "--ready-timeout", "60", "--log-level", "INFO"],
                   tmp / f"{kind}-world.log", code)
    procs = [world]
    rss: list[tuple[float, int]] = []
    hwm = None
    flood: dict = {}
    try:
        for i in range(a.robots):
            procs.append(_start([*swarm, "robot", "--id", str(i), "--run", run, "--connect", ep],
                                tmp / f"{kind}-robot{i}.log", code))
        deadline = time.monotonic() + 90
        while "listening on" not in (tmp / f"{kind}-world.log").read_text():  # a loaded host imports slowly
            if time.monotonic() > deadline or world.poll() is not None:
                raise RuntimeError(f"the world did not start: {(tmp / f'{kind}-world.log').read_text()[-2000:]}")
            time.sleep(0.05)
        with open_session(client_config([ep], connect_timeout_ms=20000)) as s:
            listener = Listener(s, Keys(run))
            deadline = time.monotonic() + 90
            while "the episode starts" not in (tmp / f"{kind}-world.log").read_text():
                if time.monotonic() > deadline or world.poll() is not None:
                    raise RuntimeError(f"the episode did not start: {(tmp / f'{kind}-world.log').read_text()[-2000:]}")
                time.sleep(0.05)
            t0 = time.monotonic()
            fl = None
            if kind != "none":
                fl = subprocess.Popen([sys.executable, __file__, "--flooder", kind, "--endpoint", ep, "--run", run,
                                       "--flooder-id", str(a.flooder_id), "--hw", *map(str, a.shape)],
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      text=True, start_new_session=True, cwd=REPO, preexec_fn=dying_with_me())
                procs.append(fl)
            while world.poll() is None and time.monotonic() - t0 < a.ticks / a.rate * 4 + 60:
                kb = _status_kb(world.pid, "VmRSS")
                if kb is not None:
                    rss.append((time.monotonic() - t0, kb))
                    hwm = _status_kb(world.pid, "VmHWM") or hwm
                time.sleep(0.25)
            if fl is not None:
                if fl.poll() is None:
                    os.kill(fl.pid, signal.SIGTERM)
                text = fl.communicate(timeout=30)[0]
                flood = json.loads(text.strip().splitlines()[-1]) if text.strip().startswith("{") else {"error": text[-500:]}
            world.wait(timeout=60)
            listener.close()
    finally:
        end_by_pid(procs)
    d = json.loads(out.read_text()) if out.exists() else {}
    log = (tmp / f"{kind}-world.log").read_text()
    m = d.get("metrics", {})
    mb = [kb / 1024 for _, kb in rss]
    return {
        "code": str(code), "log_tail": "\n".join(x for x in log.splitlines() if not re.search("[\u2500-\u257f]", x))[-800:],
        "flood": kind, "world_rc": world.returncode, "ticks": m.get("ticks"), "wall_s": m.get("wall_s"),
        "tick_rate": (m.get("ticks") or 0) / m["wall_s"] if m.get("wall_s") else None,
        "behind_s": d.get("behind_s"), "cpu_s": d.get("episode_cpu_s"), "loop_cpu_s": d.get("episode_loop_cpu_s"),
        "rss_start_mb": mb[0] if mb else None, "rss_max_mb": max(mb) if mb else None,
        "rss_end_mb": mb[-1] if mb else None, "hwm_mb": hwm / 1024 if hwm else None,
        "counters": d.get("counters"), "log_lines": log.count("\n"), "log_bytes": len(log),
        "traceback": "Traceback" in log, "team": listener.summary(), "flooder": flood,
        "coverage": m.get("coverage"), "comm_ratio": m.get("comm_ratio"),
    }


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def report(a, rows: list[dict], stem: Path, start: str) -> None:
    lines = [f"# Flood bench ({a.mode}, {a.robots} robots, {a.map}, {a.ticks} ticks at {a.rate:g} Hz, "
             f"flooder as robot {a.flooder_id})", "", header_line(start), "",
             "| code | flood | sent/s | world ticks/s | behind s | world CPU s | RSS start/max MB | peak MB | "
             "team delivered | delay median / p95 / max ms | dropped (undecoded, flood, overflow, malformed, oversize, unexpected) "
             "| log lines |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c, t, f = r["counters"] or {}, r["team"], r["flooder"]
        rate = f["sent"] / f["seconds"] if f.get("seconds") else None
        lines.append(
            f"| {r['label']} | {r['flood']} | {_f(rate, '{:.0f}')} | {_f(r['tick_rate'])} | {_f(r['behind_s'])} | {_f(r['cpu_s'])} | "
            f"{_f(r['rss_start_mb'], '{:.0f}')}/{_f(r['rss_max_mb'], '{:.0f}')} | {_f(r['hwm_mb'], '{:.0f}')} | "
            f"{_f(t['delivered'])} | {_f(t['delay_median_ms'], '{:.0f}')} / {_f(t['delay_p95_ms'], '{:.0f}')} / "
            f"{_f(t['delay_max_ms'], '{:.0f}')} | {c.get('dropped_undecoded', 0)}, {c.get('dropped_flood', 0)}, {c.get('dropped_overflow', 0)}, "
            f"{c.get('dropped_malformed', 0)}, {c.get('dropped_oversize', 0)}, {c.get('dropped_unexpected', 0)} | "
            f"{r['log_lines']} |")
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    stem.with_suffix(".json").write_text(json.dumps({"args": vars(a), "rows": rows}, indent=1))
    print("\n".join(lines))


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    ap.add_argument("--floods", default="none,valid,malformed,oversized", help=f"comma-separated, of {', '.join(FLOODS)}")
    ap.add_argument("--robots", type=at_least(3, 16), default=3)
    ap.add_argument("--map", default="std")
    ap.add_argument("--ticks", type=at_least(10), default=150)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--flooder-id", type=at_least(0), default=2)
    ap.add_argument("--out", default=str(REPO / "reports" / "bench_flood"), help=OUT_HELP)
    ap.add_argument("--baseline", default=None, help="another checkout (its swarm package) to run each flood on too, "
                    "side by side: e.g. a git worktree of the commit before a change")
    ap.add_argument("--flooder", choices=FLOODS[1:], help=argparse_hidden())
    ap.add_argument("--endpoint", help=argparse_hidden())
    ap.add_argument("--run", help=argparse_hidden())
    ap.add_argument("--hw", type=int, nargs=2, default=(200, 200), help=argparse_hidden())
    a = ap.parse_args()
    if a.flooder:
        flooder(a.endpoint, a.run, a.flooder_id, a.flooder, *a.hw)
        return
    floods = [f.strip() for f in a.floods.split(",") if f.strip()]
    bad = [f for f in floods if f not in FLOODS]
    if bad:
        from worldsim.errors import InputError

        raise InputError(f"--floods {','.join(bad)}: use some of {', '.join(FLOODS)}")
    stem = out_stem(a.out, "bench_flood")
    from worldsim.maps import make_map

    a.shape = tuple(int(x) for x in make_map(a.map, seed=0).occupied.shape)
    start = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_flood_") as tmp:
        codes = [("this", REPO)] + ([("baseline", Path(a.baseline).resolve())] if a.baseline else [])
        for k, kind in enumerate(floods):
            for label, code in codes[:: -1 if k % 2 else 1]:  # interleaved, in turn first: a loaded host's drift
                # and a first run's cold caches fall on both alike
                rows.append({"label": label, **trial(a, kind, Path(tmp), code)})
                print(json.dumps(rows[-1]), flush=True)
    report(a, rows, stem, start)


def argparse_hidden() -> str:
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_flood")
