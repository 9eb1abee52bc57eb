"""``swarm maps``: list the map generators, describe a map, or write PNG previews.

swarm maps                                   # generators and the other map specs
swarm maps --map office --size 200           # one line about a map
swarm maps --preview out/ [--size N] [--seed S]   # one PNG per generator
swarm maps --preview out/ --map plan.yaml    # a PNG of one spec (a file path too)
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import TYPE_CHECKING

from swarm.runargs import integer, nonempty_path, path_text
from worldsim.errors import InputError

if TYPE_CHECKING:
    from worldsim.maps import GridMap

NAME = "maps"
HELP = "list map generators and write PNG previews"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preview",
        metavar="DIR",
        type=nonempty_path,
        default=None,
        help="write PNG previews into DIR (created if missing): one per generator, or --map's",
    )
    parser.add_argument(
        "--map",
        metavar="SPEC",
        type=path_text,
        default=None,
        help="a map spec: random, maze, office, std, floorplan, train:K, val:K, test:K or a file path",
    )
    parser.add_argument(
        "--size", type=integer, default=None, help="side in cells of generated maps (default 100)"
    )
    parser.add_argument("--seed", type=integer, default=0, help="generator seed (default 0)")


def _describe(grid: GridMap) -> str:
    free = int((~grid.occupied).sum())
    reach = int(grid.reachable().sum())
    return (
        f"{grid.name}: {grid.height}x{grid.width} cells, {grid.resolution:g} m/cell, "
        f"{grid.occupied.mean():.1%} wall, start {grid.start}, "
        f"{reach} of {free} free cells reachable"
    )


def run(args: argparse.Namespace) -> int:
    from deploy.config import check_seed_arg
    from worldsim import maps

    if args.map is None and args.preview is None:
        given = [f for f, set_ in (("--size", args.size is not None), ("--seed", args.seed != 0)) if set_]
        if given:  # the listing has no map to give them to
            raise InputError(f"{' and '.join(given)} only appl{'ies' if len(given) == 1 else 'y'} to a map: pass --map NAME or --preview DIR as well")
        print("map generators (use with --map NAME [--size N] [--seed S]):")
        for name, desc in maps.describe_generators():
            print(f"  {name:<10} {desc}")
        print("other map specs:")
        print("  std        the standard scenario: random obstacles, 100x100, the given seed")
        last = maps.SET_SIZE_MAX - 1
        print(f"  train:K    the K-th training map (K = 0..{last}; seed K; the benchmarks use K < 50)")
        print(f"  val:K      the K-th validation map, for choosing among training rounds (seed {maps.VAL_SEED_OFFSET} + K)")
        print(f"  test:K     the K-th test map, disjoint from both (seed {maps.TEST_SEED_OFFSET} + K)")
        print(f"  floorplan  the shipped ROS example ({maps.EXAMPLE_FLOORPLAN.name})")
        print("  PATH       a .png/.pgm image, a ROS map_server .yaml or a .npy array")
        return 0
    check_seed_arg(args.seed)
    specs = [args.map] if args.map is not None else list(maps.GENERATORS)
    grids = [maps.make_map(spec, seed=args.seed, size=args.size) for spec in specs]
    if args.preview is None:
        for grid in grids:
            print(_describe(grid))
        return 0
    out_dir: Path = args.preview
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--preview {str(out_dir)!r} is a file, not a folder; pass a folder for the PNGs")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(
            f"cannot create preview folder {str(out_dir)!r} ({exc.strerror or exc}); pass a writable DIR"
        ) from None
    inputs = set(maps.map_files(args.map)) if args.map is not None else set()
    outs = [out_dir / f"{re.sub(r'[^A-Za-z0-9._-]+', '_', grid.name)}.png" for grid in grids]
    for out in outs:  # every one before any is written
        if out.resolve() in inputs:  # the map's own picture: it would be replaced by its preview
            raise InputError(f"the preview {str(out)!r} would replace the map file it shows; pass another --preview DIR")
        if out.exists() and not maps.is_preview_png(out):  # an earlier preview is replaced, nothing else
            raise InputError(f"the preview {str(out)!r} would replace a file that is not a preview of swarm maps "
                             "(or one from before 2026-12-24, which carries no mark); pass another --preview DIR, or "
                             "move that file")
    for grid, out in zip(grids, outs, strict=True):
        maps.save_preview_png(grid, out)
        print(f"{_describe(grid)} -> {out}")
    return 0
