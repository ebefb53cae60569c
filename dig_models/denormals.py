"""Flushing denormal floats to zero on the CPU, where DIG's hot loops make many of them.

A sixth of the skinning field's 13,718-way softmax outputs lie below float32's smallest normal
number (1.2e-38); x86 CPUs compute with such values far more slowly (softmax and w(x) × body
weights of 2,000 points: 0.63–0.72 s, flushed 0.11–0.12 s). Values that small change no figure.
"""
from __future__ import annotations

from contextlib import contextmanager

_depth = 0  # torch has no getter for the flag; nesting is counted instead


@contextmanager
def flush_denormals(enabled: bool = True):
    """Inside the block torch flushes denormals to zero on the calling thread (where the ops of
    one torch thread run); on leaving the outermost block, torch's default (no flushing) returns."""
    global _depth
    if not enabled:
        yield
        return
    import torch

    if _depth == 0:
        torch.set_flush_denormal(True)
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0:
            torch.set_flush_denormal(False)
