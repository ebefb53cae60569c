"""`dig train ...`: one sub-subcommand per trainer.

    dig train sdf | weights | displacement | ensemble | pose-prior

Each module in ``TRAIN_MODULES`` defines ``register_train(train_subparsers)``; heavy
imports happen inside the command functions so ``dig --help`` stays fast.
"""
from __future__ import annotations

import importlib

TRAIN_MODULES: tuple[str, ...] = (
    "dig_models.train_sdf",        # sdf
    "dig_models.train_skinning",   # weights, displacement, ensemble
    "dig_models.pose_prior_train",  # pose-prior
)

# old spellings (argv words) → new, kept for one release (:func:`fitting.cli.resolve_alias`)
ALIASES = {("train", "blend"): ("train", "weights"), ("train", "deform"): ("train", "displacement")}
# old flag spellings of the trainers → new (the old one still parses, hidden from --help)
FLAG_ALIASES = {"--blend": "--weights-file"}


def current_spelling(command: str) -> str:
    """A recorded ``dig train ...`` command line in today's spelling: the trainer's name
    (``dig train blend`` → ``dig train weights``) and its flags (``--blend FILE`` →
    ``--weights-file FILE``); both spellings run the same trainer. Paths are left as recorded
    (``runs/blend_upper/...`` names the folder that run wrote)."""
    for old, new in ALIASES.items():
        prefix = " ".join(("dig", *old))
        if command == prefix or command.startswith(prefix + " "):
            command = " ".join(("dig", *new)) + command[len(prefix):]
            break
    if not command.startswith("dig train "):
        return command
    words = command.split(" ")
    for i, w in enumerate(words):
        for flag, now in FLAG_ALIASES.items():
            if w == flag or w.startswith(flag + "="):
                words[i] = now + w[len(flag):]
    return " ".join(words)


def register(sub) -> None:
    """Add ``dig train`` and its trainers to the CLI."""
    p = sub.add_parser("train", help="train a model (garment SDF, skinning weights, pose displacement, pose prior)")
    tsub = p.add_subparsers(dest="trainer", metavar="MODEL")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    for name in TRAIN_MODULES:
        importlib.import_module(name).register_train(tsub)
