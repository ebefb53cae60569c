"""`dig eval ...`: one sub-subcommand per evaluation.

    dig eval models | synthetic | real

This module owns the ``eval`` group; each module in ``EVAL_MODULES`` defines
``register_eval(eval_subparsers)`` adding its evaluation, with the heavy imports inside the
command functions so ``dig --help`` stays fast.
"""
from __future__ import annotations

import importlib

EVAL_MODULES: tuple[str, ...] = (
    "dig_models.eval_commands",  # models: the garment models' reconstruction / deformation tables
    "fitting.eval_synthetic",    # synthetic: fits of rendered held-out garments against the truth
    "fitting.eval_real",         # real: fits of real photos, scored at full resolution
)

# old spellings (argv words) → new, kept for one release (:func:`fitting.cli.resolve_alias`)
ALIASES = {("eval-synthetic",): ("eval", "synthetic")}


def register(sub) -> None:
    """Add ``dig eval`` and its evaluations to the CLI."""
    p = sub.add_parser("eval", help="evaluate the models and the fit (model tables, synthetic renders, real photos)")
    esub = p.add_subparsers(dest="evaluation", metavar="WHAT")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    for name in EVAL_MODULES:
        importlib.import_module(name).register_eval(esub)
