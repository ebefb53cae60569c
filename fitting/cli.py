"""The `dig` command line: one entry point, one subcommand per job.

    dig data {garments, make, preprocess, import-cloth3d, show}
    dig train {sdf, weights, displacement, ensemble, pose-prior}
    dig eval {models, synthetic, real}
    dig fit | dig batch | dig doctor | dig example

Every expected error becomes one line on stderr: a refused input (bad or missing file, bad
flag) exits with status 2, a failure of the machine or a library with 1, and a batch or an
evaluation that ran but lost some items with 1; ``DIG_DEBUG=1`` shows the traceback instead.

The old spellings in each module's ``ALIASES`` (e.g. ``dig eval-synthetic``) still run, with
one line on stderr naming the new one; they are not in the parser, so no help lists them.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys


# Each module below defines ``register(subparsers)`` adding its subcommand or group, and may
# define ``ALIASES``: {old argv words: new argv words}. The modules import their heavy
# dependencies inside the command functions, so ``dig --help`` stays fast.
COMMAND_MODULES = (
    "data.commands",             # dig data ...
    "dig_models.commands",       # dig train ...
    "fitting.eval_commands",     # dig eval ...
    "fitting.fit_command",       # dig fit
    "fitting.batch",             # dig batch
    "fitting.doctor",            # dig doctor
    "fitting.example_command",   # dig example
)

# the dest of each group's sub-subcommand, for the name in error lines ("dig eval real: error: ...")
_GROUP_DESTS = ("data_command", "trainer", "evaluation")


def aliases() -> dict[tuple[str, ...], tuple[str, ...]]:
    """Every old spelling (argv words) → its new spelling, from the modules' ``ALIASES``."""
    out: dict[tuple[str, ...], tuple[str, ...]] = {}
    for name in COMMAND_MODULES:
        out.update(getattr(importlib.import_module(name), "ALIASES", {}))
    return out


def resolve_alias(argv: list[str]) -> list[str]:
    """``argv`` with an old spelling of its command replaced by the new one, and one line on
    stderr saying so; unchanged when it spells no old command."""
    start = 0
    while start < len(argv) and argv[start].startswith("-"):  # dig's own flags (-v) come first
        start += 1
    for old, new in sorted(aliases().items(), key=lambda kv: -len(kv[0])):
        if tuple(argv[start:start + len(old)]) == old:
            print(f"dig: `dig {' '.join(old)}` is now `dig {' '.join(new)}`", file=sys.stderr)
            return [*argv[:start], *new, *argv[start + len(old):]]
    return argv


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dig", description="DIG: fit bodies and implicit garments to segmented photos.")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = resolve_alias(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    command = " ".join([args.command, *(getattr(args, d) for d in _GROUP_DESTS if getattr(args, d, None))])
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("dig: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, FileNotFoundError, KeyError) as e:  # a refused input
        if os.environ.get("DIG_DEBUG"):
            raise
        print(f"dig {command}: error: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, OSError) as e:  # the machine or a library failed
        if os.environ.get("DIG_DEBUG"):
            raise
        print(f"dig {command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
