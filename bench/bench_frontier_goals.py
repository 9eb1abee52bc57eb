"""Frontier goals at the centroid or in view: the same in-process episodes under both rules
of ``GoalConfig.frontier_goal``, side by side (``bench_ab.py`` with that option).

    python bench/bench_frontier_goals.py [--maps 50] [--deciders greedy-conn,nearest] [--workers 2]
                                          [--out reports/bench_frontier_goals]

The centroid rule (the default before 2026-12-18, which the checkpoints here were trained
on) puts a cluster's goal at the reachable cell nearest its centroid. For a ring of frontier
around a disk the lidar has seen, that is the disk's centre, farther than the lidar reaches
from every frontier cell: a robot sent there sees nothing new, and a team can go back and
forth between two such goals for ever. ``in_view`` (the default) moves such a goal to the ring.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ab import run
from paper import OUT_HELP, ArgumentParser, at_least, checkout, out_stem

RULES = ("centroid", "in_view")


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--maps", type=at_least(1), default=50)
    ap.add_argument("--deciders", default="greedy-conn,nearest")
    ap.add_argument("--workers", type=at_least(1, 64), default=2)
    ap.add_argument("--out", default=checkout("reports/bench_frontier_goals"), help=OUT_HELP)
    a = ap.parse_args()
    md = run("goals.frontier_goal", list(RULES), [s for s in a.deciders.split(",") if s], a.maps, a.workers,
             out_stem(a.out, "bench_frontier_goals"), "Frontier goals: centroid or in view", args=vars(a),
             note="The learned policies were trained on centroid candidates; `--deciders` can add one "
                  "(`shield:policy/checkpoints/default.onnx`) to see how it fares on the other rule as it is.")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_frontier_goals")
