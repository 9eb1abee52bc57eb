"""``swarm bench``: benchmarks that regenerate files under ``reports/``.

    swarm bench paper [--quick] [--workers 2] [--out reports] [--manifest FILE]
                      [--benchmarks BENCHMARKS.md] [--dry-run]

``paper`` is the paper's evaluation on our environments (Tables I and II, generalisation,
coverage and training plots, pass/fail targets; see ``bench/paper.py``). ``--quick`` runs a
reduced protocol in under a quarter hour on two cores; ``--dry-run`` estimates either.
Relative paths are taken from the repository root. The implementation lives in the source
checkout's ``bench/`` folder, so this command needs a checkout (an editable install).
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
from pathlib import Path
from types import ModuleType

from swarm.runargs import integer, nonempty_path
from worldsim.errors import InputError

NAME = "bench"
HELP = "run benchmarks and write results to a file"

REPO = Path(__file__).resolve().parents[2]


def load_paper() -> ModuleType:
    """Import ``bench/paper.py`` of this checkout as ``bench.paper`` (the repository root goes
    on ``sys.path``, which spawned pool workers inherit)."""
    if not (REPO / "bench" / "paper.py").is_file():
        raise InputError(
            f"bench/paper.py not found under {REPO}; `swarm bench` needs a source checkout"
        )
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    return importlib.import_module("bench.paper")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    p = sub.add_parser(
        "paper",
        help="the paper's evaluation: tables, plots and targets into reports/ and BENCHMARKS.md",
        description="Run the paper's evaluation (Tables I/II, generalisation, plots, targets).",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="8 test maps x 1 seed, small generalisation set (under a quarter hour on 2 cores; --dry-run estimates it); its outputs go to "
        "reports/quick/ unless --out/--benchmarks say otherwise, so the full run's stay",
    )
    p.add_argument(
        "--workers", type=integer, default=2, metavar="N", help="episode processes (default 2)"
    )
    p.add_argument(
        "--out", type=nonempty_path, default=None,
        help="output folder (default: this checkout's reports/; reports/quick/ with --quick)"
    )
    p.add_argument(
        "--manifest",
        type=nonempty_path,
        default=None,
        metavar="FILE",
        help="checkpoint manifest (default: this checkout's policy/checkpoints/manifest.toml; optional)",
    )
    p.add_argument(
        "--benchmarks",
        type=nonempty_path,
        default=None,
        metavar="FILE",
        help="file whose generated section is rewritten (default: this checkout's BENCHMARKS.md; "
        "reports/quick/BENCHMARKS.md with --quick)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="print the plan and time estimate, run nothing"
    )


DEFAULTS = {"out": "reports", "manifest": "policy/checkpoints/manifest.toml", "benchmarks": "BENCHMARKS.md"}
"""Where the paper's outputs go unless told: this checkout's files, from any folder."""
QUICK_DEFAULTS = {"out": "reports/quick", "benchmarks": "reports/quick/BENCHMARKS.md"}
"""The same for ``--quick``: a smoke run of a few minutes must not replace the full run's
tables (hours of episodes, quoted by the README) in reports/ and BENCHMARKS.md."""


def _path(args: argparse.Namespace, opt: str) -> Path:
    """A path option: a given one as any command takes it (relative to the current folder),
    else the checkout's own file."""
    given = getattr(args, opt)
    if given is not None:
        return Path(given).absolute()
    quick = QUICK_DEFAULTS if getattr(args, "quick", False) else {}
    return REPO / quick.get(opt, DEFAULTS[opt])


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (non-default options only), its paths
    shell-quoted (a folder with a space in it broke the line)."""
    parts = ["swarm", "bench", "paper"]
    if args.quick:
        parts.append("--quick")
    if args.workers != 2:
        parts += ["--workers", str(args.workers)]
    for opt in DEFAULTS:
        value = getattr(args, opt)
        if value is not None:
            parts += [f"--{opt}", str(value)]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "bench", None) != "paper":
        sys.stderr.write("swarm bench: error: choose a benchmark: paper (see swarm bench --help)\n")
        return 2
    if not 1 <= args.workers <= 64:
        raise InputError(f"--workers must be in [1, 64], got {args.workers}")
    from worldsim.errors import check_writable

    manifest = _path(args, "manifest")
    if args.manifest is not None and manifest.is_dir():
        raise InputError(f"--manifest {str(manifest)!r} is a folder; pass the manifest's TOML file")
    if args.manifest is not None and not manifest.is_file():
        raise InputError(f"--manifest {str(manifest)!r} not found; check the path")
    # refused now, not after hours of episodes; a dry run too, which says what the run would do
    check_writable(_path(args, "out"), "--out", folder=True)  # a probe: nothing is left behind
    paper = load_paper()
    paper.benchmarks_file(_path(args, "benchmarks"))  # a .md file: not the manifest, not a policy
    cfg = (paper.quick_config if args.quick else paper.full_config)(workers=args.workers)
    plan, n, est, entries = paper.plan_summary(cfg, manifest)
    present = [m.name for m in plan.methods if m.spec]
    missing = [m for m in plan.methods if not m.spec]
    if broken := [m for m in missing if m.name in entries.named and args.manifest is not None]:
        m = broken[0]  # a manifest of your own: each entry it names must open
        raise InputError(
            f"--manifest {str(manifest)!r}: [methods.{m.name}] {m.missing}; fix the path, or leave the entry out"
        )
    print(f"swarm bench paper{' --quick' if args.quick else ''}: {n} episodes")
    print(f"  methods: {', '.join(present)}")
    for m in missing:
        print(f"  left out: {m.name}: {m.missing}")
    print(f"  writes: {_path(args, 'out')}/ and {_path(args, 'benchmarks')}")
    print(
        f"  estimate: ~{est / 60:.1f} min with {args.workers} worker(s) "
        "(rough: per-episode costs measured on a 2-core box, scaled by the current load)"
    )
    if args.dry_run:
        return 0

    def log(line: str) -> None:
        print(line, flush=True)

    res = paper.run_paper(
        cfg,
        out=_path(args, "out"),
        manifest_path=manifest,
        benchmarks=_path(args, "benchmarks"),
        command=_command(args),
        log=log,
    )
    for key, text in res.tables.items():
        print(f"\n## {key}\n{text}")
    for note in res.notes:
        print(f"note: {note}")
    print(f"\nwall time {res.provenance.wall_s:.0f} s; wrote:")
    for path in res.files.values():
        print(f"  {path}")
    return 0
