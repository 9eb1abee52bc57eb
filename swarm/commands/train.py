"""``swarm train``: train a follower policy.

swarm train imitate [--robots 3,4,5,6,8] [--rounds R] [--episodes E] [--epochs N] [--out DIR]
                    [--seed S] [--resume] [--no-transformer] [--no-future-poses] [--quick]
swarm train mcts    --init CKPT [--iterations N] [--episodes E] [--iters-per-search M]
                    [--depth D] [--rollout R] [--workers W] [--robots 3,4,5,6,8] [--size S]
                    [--split-penalty each|latest] [--out DIR] [--seed S] [--resume] [--quick]

``imitate`` runs behaviour cloning of the expert then DAgger rounds (policy.imitation): each
round writes ``policy.pt``, ``best.pt``, ``dataset.npz``, ``train_log.csv`` and
``state.json`` into ``--out``; ``--resume`` continues a run from its last completed round.
``mcts`` improves an imitation checkpoint with MCTS targets (policy.mcts), one row of
``train_log.csv`` per iteration, the same files and ``--resume``.
``--quick`` is a small smoke-size run (small maps, few episodes); explicit flags override it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from deploy.config import check_seed_arg
from swarm.runargs import TRAIN_EXTRA, integer, nonempty_path, path_text, real
from worldsim.errors import InputError

NAME = "train"
HELP = "train a follower policy"

# Values used when a flag is not given: the full run, and the --quick smoke run.
FULL: dict[str, Any] = {
    "robots": (3, 4, 5, 6, 8),
    "rounds": 5,
    "episodes": 20,
    "epochs": 10,
    "size": 100,
    "max_ticks": 400,
    "hidden": 64,
    "eval_episodes": 5,
    "eval_max_ticks": 1500,
    "batch_size": 32,
    "lr": 1e-3,
}
QUICK: dict[str, Any] = {
    "robots": (3, 4),
    "rounds": 2,
    "episodes": 6,
    "epochs": 4,
    "size": 50,
    "max_ticks": 200,
    "hidden": 32,
    "eval_episodes": 2,
    "eval_max_ticks": 400,
    "batch_size": 32,
    "lr": 1e-3,
}


def _robots(text: str) -> tuple[int, ...]:
    parts = [v.strip() for v in text.split(",")]
    if len(parts) > 1 and parts[-1] == "":  # a trailing comma, as in 3,4,
        parts.pop()
    try:
        if not all(v.isascii() and v.isdigit() for v in parts):
            raise ValueError
        out = tuple(int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated team sizes such as 3,4,5, got {text!r}"
        ) from None
    if not out:
        raise argparse.ArgumentTypeError("expected at least one team size, e.g. 3,4,5")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="train_command", metavar="METHOD", parser_class=type(parser))
    p = sub.add_parser(
        "imitate",
        help="imitation of the expert with DAgger",
        description="Behaviour cloning of the expert, then DAgger rounds; evaluates on validation (val) maps each round.",
    )
    p.add_argument(
        "--robots",
        type=_robots,
        default=None,
        metavar="N,N,...",
        help="team sizes of the training episodes (default 3,4,5,6,8; quick 3,4)",
    )
    p.add_argument(
        "--rounds",
        type=integer,
        default=None,
        metavar="R",
        help="DAgger rounds after behaviour cloning (default 5; quick 2)",
    )
    p.add_argument(
        "--episodes",
        type=integer,
        default=None,
        metavar="E",
        help="training episodes per round (default 20; quick 6)",
    )
    p.add_argument(
        "--epochs",
        type=integer,
        default=None,
        metavar="N",
        help="epochs per round (default 10; quick 4)",
    )
    p.add_argument(
        "--out", default="runs/imitate", type=nonempty_path, metavar="DIR", help="output folder (default runs/imitate)"
    )
    p.add_argument("--seed", type=integer, default=0, metavar="S", help="seed (default 0)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last completed round",
    )
    p.add_argument(
        "--no-transformer", action="store_true", help="ablation: no Transformer over candidates"
    )
    p.add_argument(
        "--no-future-poses",
        action="store_true",
        help="ablation: features at goals, not forward-predicted poses",
    )
    p.add_argument(
        "--quick", action="store_true", help="a small smoke-size run (small maps, few episodes)"
    )
    p.add_argument(
        "--size", type=integer, default=None, metavar="CELLS", help="map side (default 100; quick 50)"
    )
    p.add_argument(
        "--max-ticks",
        type=integer,
        default=None,
        help="tick cap of training episodes (default 400; quick 200)",
    )
    p.add_argument(
        "--hidden", type=integer, default=None, help="GIN hidden size (default 64; quick 32)"
    )
    p.add_argument("--batch-size", type=integer, default=None, help="batch size (default 32)")
    p.add_argument("--lr", type=real, default=None, help="Adam learning rate (default 1e-3)")
    p.add_argument(
        "--eval-episodes",
        type=integer,
        default=None,
        help="validation-map episodes per round (default 5; quick 2; 0: none, and best.pt is the last round's)",
    )
    p.add_argument(
        "--eval-robots", type=integer, default=5, help="team size of evaluation episodes (default 5)"
    )
    p.add_argument(
        "--tolerance",
        type=real,
        default=0.02,
        help="relative eval-return change that stops DAgger (default 0.02)",
    )
    p.add_argument(
        "--beta",
        type=real,
        default=0.0,
        help="DAgger mixing: expert with probability beta**round (default 0)",
    )
    p.add_argument(
        "--threads", type=integer, default=1,
        help="torch threads (default 1: more rarely help a network this small, and spin on a busy host; "
             "a seed reproduces a run at the same count)"
    )
    p.set_defaults(_train=_run_imitate)
    _add_mcts(sub)


def _num(x: Any) -> str:
    """A logged figure for the last line: 4 significant digits, '-' where there is none
    (no evaluation, no training step)."""
    import math

    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def _best(out: Path, evaluated: bool = True) -> str:
    """Where the best policy is; without an evaluation (--eval-episodes 0) the trainers make
    best.pt the last one, and this says so."""
    best = out / "best.pt"
    if not best.is_file():
        return "no best.pt: no round was evaluated (--eval-episodes 0)"
    return f"best: {best}" if evaluated else f"best: {best}, the last one: nothing was evaluated (--eval-episodes 0)"


def _pick(args: argparse.Namespace, key: str, attr: str | None = None) -> Any:
    v = getattr(args, attr or key)
    return v if v is not None else (QUICK if args.quick else FULL)[key]


def config_from_args(args: argparse.Namespace):
    from policy.imitation import TrainConfig
    from worldsim.config import EpisodeConfig

    rounds = _pick(args, "rounds")
    if rounds < 0:
        raise InputError(f"--rounds must be >= 0, got {rounds}")
    cfg = TrainConfig(
        seed=args.seed,
        n_robots=tuple(_pick(args, "robots")),
        map_size=_pick(args, "size"),
        episodes=_pick(args, "episodes"),
        dagger_rounds=rounds,
        epochs=_pick(args, "epochs"),
        batch_size=_pick(args, "batch_size"),
        lr=_pick(args, "lr"),
        hidden=_pick(args, "hidden"),
        use_transformer=not args.no_transformer,
        future_poses=not args.no_future_poses,
        beta=args.beta,
        max_ticks=_pick(args, "max_ticks"),
        eval_robots=args.eval_robots,
        eval_episodes=_pick(args, "eval_episodes"),
        eval_max_ticks=(QUICK if args.quick else FULL)["eval_max_ticks"],
        tolerance=args.tolerance,
        out=str(args.out),
        resume=args.resume,
        threads=args.threads,
        episode=EpisodeConfig(),
    )
    check_seed_arg(args.seed)
    cfg.validate()
    return cfg


def _run_imitate(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(f"swarm train needs torch; {TRAIN_EXTRA}") from None
    from policy.imitation import train_imitation

    cfg = config_from_args(args)  # its threads: set by train_imitation
    res = train_imitation(cfg, log=print)
    last = res.history[-1] if res.history else {}
    print(
        f"trained {res.rounds} round(s){' (converged)' if res.converged else ''}: "
        f"{res.checkpoint} ({_best(res.out, cfg.eval_episodes > 0)}), log {res.out / 'train_log.csv'}"
    )
    if last:
        print(f"last eval return {_num(last.get('eval_return'))}, agreement {_num(last.get('agreement'))}")
    return 0


# --- swarm train mcts -------------------------------------------------------------------

# Values used when a flag is not given. Measured on this project's 2-core box (one core per
# search): a search of 30 simulations x depth 2 x 30-tick rollouts on the std map takes
# ~1.1 s with 5 robots and ~3.1 s with 8 (a hidden-32 imitation policy; more when other work
# shares the cores); the quick settings take ~0.4-1 s per search, ~6 min in all (7.5 min in a QA run,
# 2026-12-24, beside other work).
MCTS_FULL: dict[str, Any] = {
    "robots": (3, 4, 5, 6, 8),
    "iterations": 5,
    "episodes": 8,
    "searches": 12,
    "search_every": 2,
    "iters_per_search": 30,
    "depth": 2,
    "rollout": 30,
    "size": 100,
    "max_ticks": 300,
    "epochs": 4,
    "eval_episodes": 5,
    "eval_max_ticks": 1500,
}
MCTS_QUICK: dict[str, Any] = {
    "robots": (3, 4),
    "iterations": 6,
    "episodes": 10,
    "searches": 12,
    "search_every": 2,
    "iters_per_search": 30,
    "depth": 2,
    "rollout": 25,
    "size": 50,
    "max_ticks": 200,
    "epochs": 4,
    "eval_episodes": 4,
    "eval_max_ticks": 400,
}


def _add_mcts(sub: Any) -> None:
    m = sub.add_parser(
        "mcts",
        help="MCTS-improved policy training from an imitation checkpoint",
        description=(
            "Improve a follower policy with MCTS lookahead (AlphaZero style): episodes with the "
            "current policy, a search at chosen follower decisions (PUCT, expansion to --depth "
            "decisions, policy rollouts to --rollout ticks after the searched decision, the paper's reward), training on the "
            "searches' targets, evaluation on validation (val) maps each iteration."
        ),
    )
    m.add_argument(
        "--init",
        required=True,
        type=path_text,
        metavar="CKPT",
        help="initial policy checkpoint (.pt from `swarm train imitate`)",
    )
    m.add_argument(
        "--iterations",
        type=integer,
        default=None,
        metavar="N",
        help="MCTS iterations (default 5; quick 6)",
    )
    m.add_argument(
        "--episodes",
        type=integer,
        default=None,
        metavar="E",
        help="training episodes per iteration (default 8; quick 10)",
    )
    m.add_argument(
        "--iters-per-search",
        type=integer,
        default=None,
        metavar="M",
        help="simulations per search, the paper's mcts_iteration_num (default 30)",
    )
    m.add_argument(
        "--depth",
        type=integer,
        default=None,
        metavar="D",
        help="tree depth in decisions, expand_max_depth (default 2)",
    )
    m.add_argument(
        "--rollout",
        type=integer,
        default=None,
        metavar="R",
        help="search horizon in ticks after the searched decision, rollout_limit: tree and policy rollouts end there (default 30; quick 25)",
    )
    m.add_argument(
        "--searches",
        type=integer,
        default=None,
        metavar="S",
        help="most searches per training episode (default 12)",
    )
    m.add_argument(
        "--search-every",
        type=integer,
        default=None,
        metavar="K",
        help="search every K-th follower decision that has a choice (default 2)",
    )
    m.add_argument(
        "--workers",
        type=integer,
        default=2,
        metavar="W",
        help="worker processes for episodes and evaluation (default 2; 1 = in process)",
    )
    m.add_argument(
        "--robots",
        type=_robots,
        default=None,
        metavar="N,N,...",
        help="team sizes of the training episodes (default 3,4,5,6,8; quick 3,4)",
    )
    m.add_argument(
        "--size", type=integer, default=None, metavar="CELLS", help="map side (default 100; quick 50)"
    )
    m.add_argument(
        "--max-ticks",
        type=integer,
        default=None,
        help="tick cap of training episodes (default 300; quick 200)",
    )
    m.add_argument("--epochs", type=integer, default=None, help="epochs per iteration (default 4)")
    m.add_argument("--lr", type=real, default=3e-4, help="Adam learning rate (default 3e-4)")
    m.add_argument("--c-puct", type=real, default=1.25, help="PUCT constant (default 1.25)")
    m.add_argument(
        "--gamma", type=real, default=0.95, help="discount per follower decision (default 0.95)"
    )
    m.add_argument(
        "--temperature",
        type=real,
        default=0.2,
        help="target temperature in reward units (default 0.2)",
    )
    m.add_argument(
        "--target",
        choices=("prior_q", "q_visited", "visits"),
        default="prior_q",
        help="supervised target (default prior_q: prior * exp(completed Q / T))",
    )
    m.add_argument(
        "--split-penalty",
        choices=("each", "latest"),
        default="each",
        help="who pays the -0.5 of a split: each follower decision whose segment spans it (default), or "
        "only the last decision made before it (the paper's one action)",
    )
    m.add_argument(
        "--eval-episodes",
        type=integer,
        default=None,
        help="validation-map episodes per iteration (default 5; quick 4; 0: none, and best.pt is the last one)",
    )
    m.add_argument(
        "--eval-robots", type=integer, default=5, help="team size of evaluation episodes (default 5)"
    )
    m.add_argument(
        "--out", default="runs/mcts", type=nonempty_path, metavar="DIR", help="output folder (default runs/mcts)"
    )
    m.add_argument("--seed", type=integer, default=0, metavar="S", help="seed (default 0)")
    m.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last completed iteration",
    )
    m.add_argument(
        "--quick",
        action="store_true",
        help="a small smoke-size run (5-10 min on 2 cores): 50x50 maps, 200-tick episodes and teams of 3-4, so more iterations and episodes than the defaults fit; explicit flags override it",
    )
    m.set_defaults(_train=_run_mcts)


def _mpick(args: argparse.Namespace, key: str, attr: str | None = None) -> Any:
    v = getattr(args, attr or key)
    return v if v is not None else (MCTS_QUICK if args.quick else MCTS_FULL)[key]


def mcts_config_from_args(args: argparse.Namespace):
    from policy.imitation import RewardConfig
    from policy.mcts import MCTSConfig
    from worldsim.config import EpisodeConfig

    check_seed_arg(args.seed)
    flags = {
        "iterations": ("--iterations", 0),
        "episodes": ("--episodes", 1),
        "iters_per_search": ("--iters-per-search", 1),
        "depth": ("--depth", 1),
        "rollout": ("--rollout", 1),
        "searches": ("--searches", 1),
        "search_every": ("--search-every", 1),
        "size": ("--size", 16),
        "max_ticks": ("--max-ticks", 1),
        "epochs": ("--epochs", 1),
        "eval_episodes": ("--eval-episodes", 0),
    }
    got = {}
    for key, (flag, lo) in flags.items():
        got[key] = int(_mpick(args, key))
        if got[key] < lo:
            raise InputError(f"{flag} must be >= {lo}, got {got[key]}")
    if args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    cfg = MCTSConfig(
        expand_max_depth=got["depth"],
        rollout_limit=got["rollout"],
        mcts_iteration_num=got["iters_per_search"],
        c_puct=args.c_puct,
        gamma=args.gamma,
        temperature=args.temperature,
        target=args.target,
        reward=RewardConfig(split_penalty=args.split_penalty),
        seed=args.seed,
        init=str(Path(args.init).absolute()) if args.init else "",  # the same file from any folder (a resume compares it)
        n_robots=tuple(_mpick(args, "robots")),
        map_size=got["size"],
        iterations=got["iterations"],
        episodes=got["episodes"],
        max_ticks=got["max_ticks"],
        searches_per_episode=got["searches"],
        search_every=got["search_every"],
        epochs=got["epochs"],
        lr=args.lr,
        eval_robots=args.eval_robots,
        eval_episodes=got["eval_episodes"],
        eval_max_ticks=(MCTS_QUICK if args.quick else MCTS_FULL)["eval_max_ticks"],
        workers=args.workers,
        out=str(args.out),
        resume=args.resume,
        episode=EpisodeConfig(),
    )
    cfg.validate()
    return cfg


def _run_mcts(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(f"swarm train needs torch; {TRAIN_EXTRA}") from None
    from policy.mcts import train_mcts

    cfg = mcts_config_from_args(args)
    res = train_mcts(cfg, log=print)
    last = res.history[-1] if res.history else {}
    print(
        f"trained {res.iterations} MCTS iteration(s): {res.checkpoint} "
        f"({_best(res.out, cfg.eval_episodes > 0)}), log {res.out / 'train_log.csv'}"
    )
    if last:
        print(f"last eval return {_num(last.get('eval_return'))}, loss {_num(last.get('loss'))}")
    return 0


def run(args: argparse.Namespace) -> int:
    fn = getattr(args, "_train", None)
    if fn is None:
        raise InputError(
            "choose a training method: `swarm train imitate` (imitation + DAgger) or `swarm train mcts` "
            "(MCTS improvement of a trained policy); see swarm train --help"
        )
    return int(fn(args) or 0)
