"""Warp logs at INFO by default (a banner on init, one line per kernel module load);
DIG's output is its own, so warp is set to warnings before anything initialises it."""
from __future__ import annotations


def quiet_warp():
    """Import warp with its logging at WARNING; returns the module."""
    import warp

    if hasattr(warp.config, "log_level") and hasattr(warp, "LOG_WARNING"):
        warp.config.log_level = warp.LOG_WARNING
    warp.config.quiet = True  # older warp releases
    return warp
