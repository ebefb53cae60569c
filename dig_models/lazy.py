"""Helpers for modules that must import without torch (the `dig` CLI builds its parser from them)."""
from __future__ import annotations

import functools


def no_grad(fn):
    """``torch.no_grad()`` as a decorator that imports torch only when ``fn`` is called."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import torch

        with torch.no_grad():
            return fn(*args, **kwargs)
    return wrapper
