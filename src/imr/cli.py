"""The one ``imr`` command. Each subcommand lives in ``imr.commands.<name>``, which defines
``add_arguments(parser)`` and ``run(args) -> int`` and calls one library function.

Command modules are imported only when their subcommand runs, so ``imr --help`` is fast
and a broken optional dependency only breaks the command that needs it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> one-line purpose (the module is imr.commands.<name>)
COMMANDS: dict[str, str] = {
    "synth": "write synthetic AV2 scenarios (parquet + map JSON + route sidecar)",
    "prep": "turn raw scenarios (av2 | synth | eth_ucy) into a memory-mappable cache",
    "train": "train a model from a YAML config (CPU, one GPU, or DDP)",
    "export": "write a checkpoint's weights only, as safetensors",
    "predict": "predict trajectories for a data folder or cache into a parquet file",
    "eval": "score predictions with the AV2 multi-/single-agent metrics",
    "submit": "write an official AV2 leaderboard submission file",
    "ensemble": "merge several prediction files by weighted k-means",
    "viz": "draw map, history, ground truth and predicted worlds",
    "demo": "the whole pipeline on the synthetic world (the main job)",
    "bench": "benchmarks: prep speed, neighbour sets, model speed and memory",
    "experiment": "run a results experiment end to end and write its table",
}


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line ``imr <cmd>: error: <problem> (see --help)``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="imr", description="IMR trajectory prediction toolkit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, purpose in COMMANDS.items():
        sub.add_parser(name, help=purpose, description=purpose, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_help(sys.stderr)
            print(f"\nimr: unknown command {argv[0]!r}", file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(f"imr.commands.{name}")
    cmd_parser = _Parser(prog=f"imr {name}", description=COMMANDS[name])
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"imr {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
