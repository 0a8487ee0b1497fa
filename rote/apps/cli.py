"""The `rote` command line. Each sub-command lives in
rote/apps/commands/<name>_cmd.py and provides `register(subparsers)`, which adds its parser and sets `func`."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings

from rote.apps import commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rote", description="Rote-DA: adapt LiDAR detectors from repeated traversals")
    parser.add_argument("--version", action="version", version=f"rote {__import__('rote').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from rote.utils.parallel import BatchError

    # An old name (of a module, an option's value) says so on the command line too.
    warnings.filterwarnings("default", category=DeprecationWarning, module=r"rote(\.|$)")

    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"rote {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BatchError as exc:
        # A task stopped at a broken input (a file that breaks its format): the
        # same one-line error as outside a task; anything else keeps its traceback.
        if not isinstance(exc.cause, (ValueError, FileNotFoundError)):
            raise
        print(
            f"rote {args.command}: error: {exc.cause} (the finished tasks kept their outputs: run again to resume "
            "once it is fixed)",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
