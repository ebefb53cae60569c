"""The `dig` command line: one entry point, one subcommand per job.

Every expected error (bad input, missing file or library) becomes one line on stderr
and a non-zero exit status; ``DIG_DEBUG=1`` shows the traceback instead.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys


def _cmd_doctor(args) -> int:
    from fitting.doctor import run_doctor

    return run_doctor()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dig", description="DIG: fit bodies and implicit garments to segmented photos.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    d = sub.add_parser("doctor", help="report the renderer, LLVM, body models, weights and a timed test render")
    d.set_defaults(func=_cmd_doctor)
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
    except (ValueError, TypeError, FileNotFoundError, RuntimeError, OSError, KeyError) as e:
        if os.environ.get("DIG_DEBUG"):
            raise
        print(f"dig {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
