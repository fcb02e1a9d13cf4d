"""``imr export --ckpt C --out W.safetensors``: model weights only, plus ``W.json`` (config)."""

from __future__ import annotations

import argparse
from pathlib import Path

from imr.commands._errors import fail


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ckpt", type=Path, required=True, help="Lightning checkpoint written by imr train")
    parser.add_argument("--out", type=Path, required=True, help="output .safetensors file (W.json is written beside it)")


def run(args: argparse.Namespace) -> int:
    # lazy: the library loads torch / pyarrow; `imr export --help` and argument errors stay fast
    from imr.inference.checkpoint import UnsafeCheckpointError, export_weights, sidecar_path

    try:
        out = export_weights(args.ckpt, args.out)
    except (FileNotFoundError, ValueError, UnsafeCheckpointError) as e:
        return fail("export", e)
    print(f"imr export: wrote {out} and {sidecar_path(out)}")
    return 0
