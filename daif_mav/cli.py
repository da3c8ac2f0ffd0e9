"""The `daif-mav` command: one subcommand per job, each registered by the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import sys

from daif_mav import __version__
from daif_mav.errors import UsageError

# subcommand name -> module exposing `register(subparsers)`; each registers a parser whose
# `func(args) -> int` runs the job.
SUBCOMMANDS = {
    "paper": "daif_mav.sim.paper",
    "sim": "daif_mav.sim.emulator.cli",
    "companion": "daif_mav.companion.cli",
    "demo": "daif_mav.demo",
    "replay": "daif_mav.viz.replay",
    "sweep": "daif_mav.sim.sweep",
    "proxy": "daif_mav.link.proxy",
    "identify": "daif_mav.companion.identify",
    "mission": "daif_mav.companion.mission_cli",
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only``, just that subcommand's module is imported (fast start, and a
    job does not depend on the others' imports)."""
    parser = argparse.ArgumentParser(prog="daif-mav", description=__doc__)
    parser.add_argument("--version", action="version", version=f"daif-mav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in SUBCOMMANDS.items():
        if only is not None and name != only:
            continue
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:  # loud: say which import failed, never drop the subcommand
            _broken(sub, name, module_name, exc)
            continue
        module.register(sub)
    return parser


def _broken(sub, name: str, module_name: str, exc: ImportError) -> None:
    """A subcommand whose module does not import: listed, and running it says why (exit 1)."""
    why = f"cannot import {module_name} ({type(exc).__name__}: {exc})"
    p = sub.add_parser(name, help=f"unavailable: {why}", add_help=False, prefix_chars="\0")
    p.add_argument("rest", nargs="*")  # whatever options were typed: the error is the import

    def fail(args) -> int:
        print(f"daif-mav {name}: {why}", file=sys.stderr)
        return 1

    p.set_defaults(func=fail)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    if argv[:1] == ["--version"]:
        chosen = ""  # no subcommand to import for the version
    parser = build_parser(chosen)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:  # only a user's mistake; any other exception is a bug: its traceback
        print(f"daif-mav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
