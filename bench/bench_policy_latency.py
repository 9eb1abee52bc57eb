"""Policy inference latency, torch vs ONNX (onnxruntime), one decision at a time (B = 1).

Skeleton: inputs are random well-formed batches (policy.inference.random_batch); the time of
building real features is not included yet. Times only ``PolicyBackend.logits`` — the same
call a robot makes — with one thread for both backends (robots share two cores).

    python bench/bench_policy_latency.py [--ckpt policy.pt] [--runs 200] [--out reports]

Writes ``<out>/bench_policy_latency.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

CANDIDATES = (16, 32, 64)
ROBOTS = (5, 8)


def _time(fn: Callable[[], object], runs: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter_ns()
        fn()
        out[i] = (time.perf_counter_ns() - t0) / 1e6
    return out


def run(ckpt: Path | None, runs: int, warmup: int, seed: int) -> dict:
    import onnxruntime
    import torch

    from policy.checkpoint import default_feature_spec, save_checkpoint
    from policy.inference import load_policy, random_batch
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
        rng = np.random.default_rng(seed)
        rows = []
        for k in CANDIDATES:
            for n in ROBOTS:
                batch = random_batch(rng, batch=1, candidates=k, robots=n, min_team=n)
                batch["cand_mask"][:] = 1.0  # all K candidates real: the worst case
                ref = None
                for name, policy in backends.items():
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
    }


def to_markdown(result: dict) -> str:
    lines = [
        "# Policy inference latency",
        "",
        f"{result['what']}; {result['threads']} thread; torch {result['torch']}, "
        f"onnxruntime {result['onnxruntime']}; checkpoint: {result['checkpoint']}.",
        "",
        "| K | N | torch p50 ms | torch p95 ms | ONNX p50 ms | ONNX p95 ms | max abs diff |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    by = {(r["backend"], r["K"], r["N"]): r for r in result["rows"]}
    for k in CANDIDATES:
        for n in ROBOTS:
            t, o = by[("torch", k, n)], by[("onnx", k, n)]
            lines.append(
                f"| {k} | {n} | {t['p50_ms']:.3f} | {t['p95_ms']:.3f} | "
                f"{o['p50_ms']:.3f} | {o['p95_ms']:.3f} | {o['max_abs_diff_vs_torch']:.1e} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: random)")
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("reports"))
    args = parser.parse_args(argv)
    result = run(args.ckpt, args.runs, args.warmup, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_policy_latency.json").write_text(json.dumps(result, indent=2) + "\n")
    md = to_markdown(result)
    (args.out / "bench_policy_latency.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
