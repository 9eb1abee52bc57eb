"""Bounded soak: N `swarm launch` runs in a row (every other one ended by Ctrl-C); after each,
no process of the run is left and its port is free again. Results to reports/soak_launch.*

    python bench/soak_launch.py [--runs 10]
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, checkout, out_stem


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie is not alive: check /proc
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def port_free(endpoint: str) -> bool:
    """Nothing listens on the port any more: a new server can listen there at once. With
    SO_REUSEADDR, as Zenoh's listener binds: connections the router closed itself stay in
    TIME_WAIT for a minute, which is TCP, not a leak; a listener left behind still fails."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
            s.listen()
            return True
        except OSError:
            return False


def main() -> int | None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--runs", type=at_least(1), default=10)
    ap.add_argument("--out", default=checkout("reports/soak_launch"), help=OUT_HELP)
    a = ap.parse_args()
    out = out_stem(a.out, "soak_launch")
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for k in range(a.runs):
            run = f"soak{k}"
            interrupt = k % 2 == 1
            cmd = [sys.executable, "-m", "swarm", "launch", "--robots", "3", "--map", "random", "--size", "40",
                   "--seed", str(k), "--decider", "greedy-conn", "--no-progress", "--run", run, "--out", td]
            if interrupt:
                cmd += ["--mode", "realtime", "--rate", "20"]
            t0 = time.monotonic()
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            stop_s = None
            if interrupt:
                time.sleep(6.0)
                t1 = time.monotonic()
                os.kill(p.pid, signal.SIGINT)
                p.wait(timeout=60)
                stop_s = time.monotonic() - t1
            else:
                p.wait(timeout=300)
            if not (Path(td) / run / "run.json").is_file():  # it failed before it wrote one: no row to measure
                print(f"soak_launch: error: run {k} (exit code {p.returncode}) wrote no run.json", file=sys.stderr)
                return 1
            info = json.loads((Path(td) / run / "run.json").read_text())
            pids = [v["pid"] for v in info["processes"].values()]
            time.sleep(0.2)
            left = [pid for pid in pids if alive(pid)]
            rows.append({"run": k, "interrupted": interrupt, "exit": p.returncode, "wall_s": time.monotonic() - t0,
                         "stop_s": stop_s, "processes": len(pids), "left_alive": left,
                         "port_free": port_free(info["connect"]),
                         "rrd": (Path(td) / run / f"{run}.rrd").is_file()})
            print(rows[-1], flush=True)
    out.with_name(out.name + ".json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}, indent=2) + "\n")
    stops = [r["stop_s"] for r in rows if r["stop_s"] is not None]
    md = [f"# Launch soak ({time.strftime('%Y-%m-%d %H:%M:%S')}): {a.runs} runs of `swarm launch --robots 3`, odd runs ended by Ctrl-C", "",
          "| run | Ctrl-C | exit | wall s | stop s | processes | left alive | port free | .rrd |", "|---:|---|---:|---:|---:|---:|---:|---|---|"]
    md += [f"| {r['run']} | {'yes' if r['interrupted'] else 'no'} | {r['exit']} | {r['wall_s']:.1f} | "
           f"{'' if r['stop_s'] is None else format(r['stop_s'], '.2f')} | {r['processes']} | {len(r['left_alive'])} | "
           f"{r['port_free']} | {r['rrd']} |" for r in rows]
    md += ["", f"Processes left behind: {sum(len(r['left_alive']) for r in rows)}; ports still bound: "
               f"{sum(not r['port_free'] for r in rows)}; Ctrl-C to exit: max {max(stops):.2f} s." if stops else ""]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "soak_launch")
