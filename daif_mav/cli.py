"""The `daif-mav` command: one subcommand per job, each registered by the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand name -> module exposing `register(subparsers)`; each registers a parser whose
# `func(args) -> int` runs the job.
SUBCOMMANDS = {
    "paper": "sim.paper",
    "sim": "sim.emulator.cli",
    "companion": "daif_mav.companion.cli",
    "demo": "daif_mav.demo",
    "replay": "daif_mav.viz.replay",
    "sweep": "sim.sweep",
    "proxy": "daif_mav.link.proxy",
}


class UsageError(Exception):
    """A user mistake: printed as one line naming the problem, exit code 2."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, just that subcommand's module is imported (fast start, and a
    job does not depend on the others' imports)."""
    parser = argparse.ArgumentParser(prog="daif-mav", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        if only is not None and name != only:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                continue  # subcommand not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    parser = build_parser(chosen)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"daif-mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"daif-mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
