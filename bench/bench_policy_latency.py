"""Policy inference latency, torch vs ONNX (onnxruntime), one decision at a time (B = 1).

Two parts, one thread for both backends (robots share two cores):

1. ``PolicyBackend.logits`` alone on random well-formed batches
   (policy.inference.random_batch), K in (16, 32, 64), N in (5, 8).
2. The decision pipeline on REAL decisions: follower DecisionContexts captured from an
   expert episode on the standard 100x100 map with exactly ``K = 32`` candidates, timed on a
   fresh (uncached) copy each run, so the forward prediction, gain lookup and comm graphs
   are included: ``features`` = :func:`policy.features.build_features`, ``logits`` = the
   backend call on those features, ``decide`` = ``PolicyDecider.scores`` (features + logits
   + softmax), ``decide+shield`` = the same with the connectivity shield (on-the-way check).

    python bench/bench_policy_latency.py [--ckpt policy.pt] [--runs 200] [--out reports]

Writes ``<out>/bench_policy_latency.json`` and ``.md``.
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, checkout, out_stem

CANDIDATES = (16, 32, 64)
ROBOTS = (5, 8)
PIPELINE_K = 32
PIPELINE_ROBOTS = (5, 8)
PIPELINE_CONTEXTS = 20


def _time(fn: Callable[[], object], runs: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter_ns()
        fn()
        out[i] = (time.perf_counter_ns() - t0) / 1e6
    return out


def capture_contexts(n_robots: int, k: int, count: int, seed: int) -> list:
    """Up to ``count`` follower DecisionContexts with exactly ``k`` candidates from an expert
    episode on the standard map (regular goals fill the slots frontiers leave)."""
    from dataclasses import replace

    from worldsim.baselines import Expert
    from worldsim.config import EpisodeConfig, GoalConfig
    from worldsim.maps import make_map
    from worldsim.runner import run_episode

    got: list = []
    expert = Expert()

    class Grab:
        name = "grab"

        def scores(self, ctx):
            if len(ctx.cands) == k and len(got) < count:
                got.append(ctx)
            return expert.scores(ctx)

    cfg = EpisodeConfig(n_robots=n_robots, max_ticks=800)
    cfg = replace(cfg, goals=GoalConfig(k_max=k, n_regular=k - 4, regular_spacing=3.0))
    run_episode(make_map("std", seed=seed), cfg, Grab(), seed=seed)
    return got


def _fresh(ctx):
    """The same decision without its cached forward prediction."""
    from worldsim.decision import DecisionContext

    return DecisionContext(ctx.knowledge, ctx.cfg, ctx.dist, ctx.cands, ctx.frontiers, ctx.rng)


def _stage_fns(ctxs: list, feats: list, policy, plain, shielded) -> dict[str, Callable[[], object]]:
    """One callable per stage, each cycling through the captured decisions."""
    import itertools

    from policy.features import build_features

    keys = ("x", "adj", "node_mask", "cand_mask")
    nxt = itertools.cycle(range(len(ctxs))).__next__
    return {
        "features": lambda: build_features(_fresh(ctxs[nxt()])),
        "logits": lambda: policy.logits(*(feats[nxt()][k][None] for k in keys)),
        "decide": lambda: plain.scores(_fresh(ctxs[nxt()])),
        "decide+shield": lambda: shielded.scores(_fresh(ctxs[nxt()])),
    }


def pipeline_rows(backends: dict, paths: dict, runs: int, warmup: int, seed: int) -> list[dict]:
    from policy.decider import PolicyDecider
    from policy.features import build_features

    rows = []
    for n in PIPELINE_ROBOTS:
        ctxs = capture_contexts(n, PIPELINE_K, PIPELINE_CONTEXTS, seed)
        if not ctxs:
            continue
        feats = [build_features(c) for c in ctxs]
        for name, policy in backends.items():
            plain = PolicyDecider(policy)
            shielded = PolicyDecider(paths[name], shield=True)
            fns = _stage_fns(ctxs, feats, policy, plain, shielded)
            for stage, fn in fns.items():
                ms = _time(fn, runs, warmup)
                rows.append({
                    "backend": name, "stage": stage, "K": PIPELINE_K, "N": n,
                    "contexts": len(ctxs), "runs": runs,
                    "p50_ms": float(np.percentile(ms, 50)),
                    "p95_ms": float(np.percentile(ms, 95)),
                    "mean_ms": float(ms.mean()),
                })
    return rows


def run(ckpt: Path | None, runs: int, warmup: int, seed: int) -> dict:
    import onnxruntime
    import torch

    from policy.checkpoint import default_feature_spec, save_checkpoint
    from policy.inference import OnnxPolicy, load_policy, random_batch
    from policy.network import FollowerNet, NetConfig
    from policy.onnx_export import export_onnx

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    label = str(ckpt) if ckpt is not None else "random init"
    with tempfile.TemporaryDirectory() as tmp:
        if ckpt is None:
            ckpt = Path(tmp) / "random.pt"
            cfg = NetConfig()
            save_checkpoint(ckpt, FollowerNet(cfg).eval(), cfg, default_feature_spec(), {})
        onnx_path = export_onnx(ckpt, Path(tmp) / "policy.onnx")
        backends = {"torch": load_policy(ckpt), "onnx": load_policy(onnx_path, threads=1)}
        # part 1 only: onnxruntime's other graph optimisation level, side by side with the default
        levels = {"onnx": lambda: OnnxPolicy(onnx_path, threads=1),
                  "onnx (all)": lambda: OnnxPolicy(onnx_path, threads=1, optimization="all")}
        load_ms = {name: float(np.median(_time(make, 9, 1))) for name, make in levels.items()}
        every = {**backends, "onnx (all)": levels["onnx (all)"]()}
        rng = np.random.default_rng(seed)
        rows = []
        for k in CANDIDATES:
            for n in ROBOTS:
                batch = random_batch(rng, batch=1, candidates=k, robots=n, min_team=n)
                batch["cand_mask"][:] = 1.0  # all K candidates real: the worst case
                ref = None
                for name, policy in every.items():
                    ms = _time(lambda p=policy, b=batch: p.logits(**b), runs, warmup)
                    out = policy.logits(**batch)
                    ref = out if ref is None else ref
                    rows.append(
                        {
                            "backend": name,
                            "B": 1,
                            "K": k,
                            "N": n,
                            "runs": runs,
                            "p50_ms": float(np.percentile(ms, 50)),
                            "p95_ms": float(np.percentile(ms, 95)),
                            "mean_ms": float(ms.mean()),
                            "max_abs_diff_vs_torch": float(np.abs(out - ref).max()),
                        }
                    )
        pipeline = pipeline_rows(backends, {"torch": ckpt, "onnx": onnx_path}, runs, warmup, seed)
    return {
        "bench": "policy_latency",
        "what": "PolicyBackend.logits only (no feature building), random inputs, B=1",
        "checkpoint": label,
        "threads": 1,
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "rows": rows,
        "onnx_session_ms": load_ms,
        "pipeline_what": "real DecisionContexts (std map, expert episode), fresh copy per run, B=1",
        "pipeline": pipeline,
    }


def to_markdown(result: dict) -> str:
    lines = [
        "# Policy inference latency",
        "",
        f"{result['what']}; {result['threads']} thread; torch {result['torch']}, "
        f"onnxruntime {result['onnxruntime']}; checkpoint: {result['checkpoint']}.",
        "",
        "ONNX: onnxruntime at the graph optimisation level the runtime uses (`basic`); *ONNX (all)*: the same "
        "file at level `all`, side by side (its ratio to the default: above 1 means slower).",
        "",
        "| K | N | torch p50 ms | torch p95 ms | ONNX p50 ms | ONNX p95 ms | max abs diff | ONNX (all) p50 ms "
        "| (all) / ONNX | (all): max abs diff |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    by = {(r["backend"], r["K"], r["N"]): r for r in result["rows"]}
    for k in CANDIDATES:
        for n in ROBOTS:
            t, o = by[("torch", k, n)], by[("onnx", k, n)]
            a = by.get(("onnx (all)", k, n))
            more = (f" {a['p50_ms']:.3f} | {a['p50_ms'] / o['p50_ms']:.2f} | {a['max_abs_diff_vs_torch']:.1e} |"
                    if a else " | | |")
            lines.append(
                f"| {k} | {n} | {t['p50_ms']:.3f} | {t['p95_ms']:.3f} | "
                f"{o['p50_ms']:.3f} | {o['p95_ms']:.3f} | {o['max_abs_diff_vs_torch']:.1e} |" + more
            )
    load = result.get("onnx_session_ms")
    if load:
        lines += ["", "Building the ONNX session (the file read, checked and probed; median of 9): "
                  + ", ".join(f"{name} {ms:.1f} ms" for name, ms in load.items()) + "."]
    pipe = result.get("pipeline") or []
    if pipe:
        lines += [
            "",
            f"## Decision pipeline on real decisions ({result['pipeline_what']})",
            "",
            "| backend | N | K | features p50/p95 ms | logits p50/p95 ms | decide p50/p95 ms "
            "| decide+shield p50/p95 ms |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        by = {(r["backend"], r["N"], r["stage"]): r for r in pipe}
        for name in ("torch", "onnx"):
            for n in PIPELINE_ROBOTS:
                if (name, n, "features") not in by:
                    continue
                cells = [
                    f"{by[(name, n, st)]['p50_ms']:.3f} / {by[(name, n, st)]['p95_ms']:.3f}"
                    for st in ("features", "logits", "decide", "decide+shield")
                ]
                lines.append(f"| {name} | {n} | {PIPELINE_K} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    parser.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: random)")
    parser.add_argument("--runs", type=at_least(1), default=200)
    parser.add_argument("--warmup", type=at_least(0), default=20)
    parser.add_argument("--seed", type=at_least(0, 2**32 - 1), default=0)  # numpy's and torch's seed range
    parser.add_argument("--out", default=checkout("reports/bench_policy_latency"), help=OUT_HELP)
    args = parser.parse_args(argv)
    out = out_stem(args.out, "bench_policy_latency")
    result = run(args.ckpt, args.runs, args.warmup, args.seed)
    out.with_name(out.name + ".json").write_text(json.dumps(result, indent=2) + "\n")
    md = to_markdown(result)
    out.with_name(out.name + ".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_policy_latency")
