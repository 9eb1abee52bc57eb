"""``swarm export ckpt.pt -o ckpt.onnx``: torch checkpoint -> ONNX, with a parity check.

After export it runs the checkpoint in torch and the ONNX file in onnxruntime on random
batches of several (batch, candidates, robots) shapes and prints the largest logit
difference; exit 1 if that exceeds ``--tolerance``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from swarm.runargs import TRAIN_EXTRA, integer, nonempty_path, real
from worldsim.errors import InputError

NAME = "export"
HELP = "export a torch checkpoint to ONNX"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=nonempty_path, help="torch checkpoint (.pt) to export")
    parser.add_argument(
        "-o", "--output", type=nonempty_path, default=None, help="ONNX file to write (default: <ckpt>.onnx)"
    )
    parser.add_argument("--opset", type=integer, default=17, help="ONNX opset (default 17)")
    parser.add_argument(
        "--tolerance",
        type=real,
        default=1e-4,
        help="largest torch-vs-onnxruntime logit difference accepted (default 1e-4)",
    )
    parser.add_argument("--seed", type=integer, default=0, help="seed of the parity batches")
    parser.add_argument("--force", action="store_true",
                        help="replace the output if it exists (it is replaced only once the export passes its parity check)")


def run(args: argparse.Namespace) -> int:
    import math
    import os

    from worldsim.errors import check_writable, written

    ckpt: Path = args.checkpoint
    out: Path = args.output if args.output is not None else ckpt.with_suffix(".onnx")
    if ckpt.is_dir():
        raise InputError(f"checkpoint '{ckpt}' is a folder; pass the .pt file in it")
    if not ckpt.is_file():
        from policy.inference import shipped_hint

        raise InputError(f"checkpoint '{ckpt}' not found{shipped_hint(ckpt)}")
    if ckpt.suffix.lower() == ".onnx":
        raise InputError(f"'{ckpt}' is an ONNX file already; swarm export takes a torch checkpoint (.pt)")
    if ckpt.suffix.lower() not in (".pt", ".pth"):  # the parity check loads it by its suffix
        has = f"suffix {ckpt.suffix!r}" if ckpt.suffix else "no suffix"
        raise InputError(f"checkpoint '{ckpt}' has {has}; swarm export takes a torch checkpoint named .pt or .pth, "
                         "so rename it")
    if out.is_dir():
        raise InputError(f"output '{out}' is a folder; pass a file in it, e.g. -o {out / (ckpt.stem + '.onnx')}")
    if out.suffix.lower() != ".onnx":
        raise InputError(f"output '{out}' must end in .onnx; pass e.g. -o {ckpt.stem}.onnx")
    if out.resolve() == ckpt.resolve():
        raise InputError(f"output '{out}' would overwrite the checkpoint; pass another -o")
    if not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        raise InputError(f"--tolerance {args.tolerance}: must be a finite number >= 0, e.g. 1e-4")
    from deploy.config import check_seed_arg

    check_seed_arg(args.seed)
    check_writable(out, "-o", beside=True)
    if out.exists() and not args.force:
        # <ckpt>.onnx beside policy/checkpoints/default.pt is the default policy every robot loads
        raise InputError(f"output '{out}' exists; pass --force to replace it, or another -o")
    for module in ("torch", "onnx"):  # the train extra: the export writes the model with onnx
        try:
            importlib.import_module(module)
        except ImportError:
            raise InputError(f"swarm export needs {module}; {TRAIN_EXTRA}") from None
    from policy.onnx_export import export_onnx, parity

    # exported and checked beside the output; it replaces the output only once it passes
    tmp = out.with_name(f".{out.stem}.exporting.onnx")
    try:
        with written(out, "-o"):
            export_onnx(ckpt, tmp, opset=args.opset)
        diff = parity(ckpt, tmp, seed=args.seed)
        print(f"parity: max |torch - onnxruntime| logit difference = {diff:.3g}")
        if not diff <= args.tolerance:
            print(
                f"swarm export: parity check failed: {diff:.3g} > tolerance {args.tolerance:g}; "
                f"the ONNX export does not reproduce the checkpoint, so '{out}' was not written",
                file=sys.stderr,
            )
            return 1
        with written(out, "-o"):
            os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"exported {ckpt} -> {out} (opset {args.opset})")
    return 0
