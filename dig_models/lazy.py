"""Helpers for modules that must import without torch (the `dig` CLI builds its parser from them)."""
from __future__ import annotations

import argparse
import functools
import sys


def no_grad(fn):
    """``torch.no_grad()`` as a decorator that imports torch only when ``fn`` is called."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import torch

        with torch.no_grad():
            return fn(*args, **kwargs)
    return wrapper


class RenamedFlag(argparse.Action):
    """A flag's old spelling, hidden from ``--help``: stores its value under the new flag's
    ``dest`` and names the new spelling on stderr (``--new`` from ``dest``)."""

    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, help=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"dig: {option_string} is now --{self.dest.replace('_', '-')}", file=sys.stderr)
        setattr(namespace, self.dest, values)
