"""The `dig` command line: one entry point, one subcommand per job.

Every expected error becomes one line on stderr: a refused input (bad or missing file, bad
flag) exits with status 2, a failure of the machine or a library with 1, and a batch or an
evaluation that ran but lost some items with 1; ``DIG_DEBUG=1`` shows the traceback instead.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys


# Each module below defines ``register(subparsers)`` adding its subcommands; the
# modules import their heavy dependencies inside the command functions, so
# ``dig --help`` stays fast.
COMMAND_MODULES = (
    "fitting.doctor",
    "dig_models.commands",
    "data.preprocess_commands",
    "data.commands",
    "fitting.fit_command",
    "fitting.batch",
    "dig_models.eval_commands",
    "fitting.eval_synthetic",
    "fitting.eval_real",  # after dig_models.eval_commands: it adds `dig eval real`
)


def build_parser() -> argparse.ArgumentParser:
    import importlib

    p = argparse.ArgumentParser(prog="dig", description="DIG: fit bodies and implicit garments to segmented photos.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("dig: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, FileNotFoundError, KeyError) as e:  # a refused input
        if os.environ.get("DIG_DEBUG"):
            raise
        print(f"dig {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, OSError) as e:  # the machine or a library failed
        if os.environ.get("DIG_DEBUG"):
            raise
        print(f"dig {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
