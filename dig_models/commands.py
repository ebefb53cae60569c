"""`dig train ...`: one sub-subcommand per trainer.

Each module in ``TRAIN_MODULES`` defines ``register_train(train_subparsers)``; heavy
imports happen inside the command functions so ``dig --help`` stays fast.
"""
from __future__ import annotations

import importlib

TRAIN_MODULES: tuple[str, ...] = (
    "dig_models.pose_prior_train",
    "dig_models.train_sdf",
    "dig_models.train_skinning",
)


def register(sub) -> None:
    """Add ``dig train`` and its trainers to the CLI."""
    p = sub.add_parser("train", help="train a model (pose prior, garment SDF, skinning field, pose displacement)")
    tsub = p.add_subparsers(dest="trainer", metavar="MODEL")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    for name in TRAIN_MODULES:
        importlib.import_module(name).register_train(tsub)
