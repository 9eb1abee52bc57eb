"""``swarm train``: train a follower policy.

swarm train imitate [--robots 3,4,5,6,8] [--rounds R] [--episodes E] [--epochs N] [--out DIR]
                    [--seed S] [--resume] [--no-transformer] [--no-future-poses] [--quick]
swarm train mcts    (not implemented yet)

``imitate`` runs behaviour cloning of the expert then DAgger rounds (policy.imitation): each
round writes ``policy.pt``, ``best.pt``, ``dataset.npz``, ``train_log.csv`` and
``state.json`` into ``--out``; ``--resume`` continues a run from its last completed round.
``--quick`` is a small smoke-size run (small maps, few episodes); explicit flags override it.
"""

from __future__ import annotations

import argparse
from typing import Any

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
    try:
        out = tuple(int(v) for v in text.split(",") if v.strip())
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
        description="Behaviour cloning of the expert, then DAgger rounds; evaluates on test maps each round.",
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
        type=int,
        default=None,
        metavar="R",
        help="DAgger rounds after behaviour cloning (default 5; quick 2)",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        metavar="E",
        help="training episodes per round (default 20; quick 6)",
    )
    p.add_argument(
        "--epochs",
        type=int,
        default=None,
        metavar="N",
        help="epochs per round (default 10; quick 4)",
    )
    p.add_argument(
        "--out", default="runs/imitate", metavar="DIR", help="output folder (default runs/imitate)"
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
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
        "--size", type=int, default=None, metavar="CELLS", help="map side (default 100; quick 50)"
    )
    p.add_argument(
        "--max-ticks",
        type=int,
        default=None,
        help="tick cap of training episodes (default 400; quick 200)",
    )
    p.add_argument(
        "--hidden", type=int, default=None, help="GIN hidden size (default 64; quick 32)"
    )
    p.add_argument("--batch-size", type=int, default=None, help="batch size (default 32)")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-3)")
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=None,
        help="test-map episodes per round (default 5; quick 2)",
    )
    p.add_argument(
        "--eval-robots", type=int, default=5, help="team size of evaluation episodes (default 5)"
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.02,
        help="relative eval-return change that stops DAgger (default 0.02)",
    )
    p.add_argument(
        "--beta",
        type=float,
        default=0.0,
        help="DAgger mixing: expert with probability beta**round (default 0)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's choice)"
    )
    p.set_defaults(_train=_run_imitate)
    m = sub.add_parser(
        "mcts",
        help="MCTS-improved policy training (not implemented yet)",
        description="MCTS-improved policy training (not implemented yet).",
    )
    m.set_defaults(_train=_run_mcts)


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
        episode=EpisodeConfig(),
    )
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    cfg.validate()
    return cfg


def _run_imitate(args: argparse.Namespace) -> int:
    try:
        import torch
    except ImportError:
        raise InputError(
            "swarm train needs torch; install it with pip install -e '.[train]'"
        ) from None
    from policy.imitation import train_imitation

    if args.threads is not None:
        if args.threads < 1:
            raise InputError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    cfg = config_from_args(args)
    res = train_imitation(cfg, log=print)
    last = res.history[-1] if res.history else {}
    print(
        f"trained {res.rounds} round(s){' (converged)' if res.converged else ''}: "
        f"{res.checkpoint} (best: {res.out / 'best.pt'}), log {res.out / 'train_log.csv'}"
    )
    if last:
        print(f"last eval return {last.get('eval_return')}, agreement {last.get('agreement')}")
    return 0


def _run_mcts(args: argparse.Namespace) -> int:
    raise InputError("swarm train mcts is not implemented yet; use `swarm train imitate`")


def run(args: argparse.Namespace) -> int:
    fn = getattr(args, "_train", None)
    if fn is None:
        raise InputError(
            "choose a training method: `swarm train imitate` (or see swarm train --help)"
        )
    return int(fn(args) or 0)
