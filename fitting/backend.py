"""Mitsuba / Dr.Jit initialisation, done in exactly one place.

Dr.Jit's LLVM backend needs libLLVM >= 16 (older ones abort inside the JIT with
``LLVM ERROR: Cannot select ... fminimum``). The library is chosen when drjit is
first imported, so :func:`init_mitsuba` sets ``DRJIT_LIBLLVM_PATH`` *before* that
import. On a machine with a usable CUDA device the ``cuda_ad_rgb`` variant is used.
"""
from __future__ import annotations

import glob
import logging
import os
import re
import sys
from dataclasses import dataclass

logger = logging.getLogger(__name__)

MIN_LLVM_MAJOR = 16
LLVM_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
)
INSTALL_HINT = (
    "no libLLVM >= {min} found (searched {where}); Dr.Jit needs it on the CPU: "
    "install it with `apt-get install libllvm19` (or set DRJIT_LIBLLVM_PATH to a libLLVM >= {min})"
)


class BackendError(RuntimeError):
    """Mitsuba/Dr.Jit cannot be initialised on this machine."""


@dataclass(frozen=True)
class BackendInfo:
    variant: str          # the Mitsuba variant in use, e.g. 'llvm_ad_rgb'
    device: str           # 'cpu' or 'cuda'
    libllvm: str | None   # path of the libLLVM used (CPU only)


_STATE: dict[str, BackendInfo] = {}  # cache: the variant is process-global in Mitsuba


def llvm_major(path: str) -> int | None:
    """LLVM major version encoded in a library file name (``libLLVM.so.19.1`` → 19)."""
    name = os.path.basename(path)
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", name) or re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm(globs: tuple[str, ...] = LLVM_SEARCH_GLOBS, min_major: int = MIN_LLVM_MAJOR) -> str:
    """Path of the newest libLLVM with major version >= ``min_major``.

    ``DRJIT_LIBLLVM_PATH`` wins when it is set and names an existing file.

    Raises:
        BackendError: with a one-line install hint when no suitable library exists.
    """
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env and os.path.isfile(env):
        return env
    found: list[tuple[int, str]] = []
    for pattern in globs:
        for path in glob.glob(pattern):
            major = llvm_major(path)
            if major is not None and major >= min_major and os.path.isfile(path):
                found.append((major, path))
    if not found:
        raise BackendError(INSTALL_HINT.format(min=min_major, where=", ".join(globs)))
    found.sort(key=lambda t: (t[0], -len(t[1])))  # newest major; shortest (canonical) name
    return found[-1][1]


def cuda_usable() -> bool:
    """True when torch sees a CUDA device (the drjit CUDA backend then works too)."""
    try:
        import torch
        return torch.cuda.is_available()
    except Exception:  # torch missing or broken CUDA install: use the CPU
        return False


def init_mitsuba(device: str = "auto") -> BackendInfo:
    """Select the Mitsuba variant once per process and return what was chosen.

    Args:
        device: ``'auto'`` (CUDA when usable, else CPU), ``'cpu'`` or ``'cuda'``.

    Raises:
        BackendError: no suitable LLVM on the CPU, CUDA asked for but unusable, or a
            second call asking for another device than the first.
    """
    if device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {device!r}")
    want = ("cuda" if cuda_usable() else "cpu") if device == "auto" else device
    if "info" in _STATE:
        info = _STATE["info"]
        if device != "auto" and info.device != want:
            raise BackendError(f"Mitsuba already runs on {info.device}; cannot switch to {want} in one process")
        return info
    if want == "cuda" and not cuda_usable():
        raise BackendError("--device cuda asked for, but no CUDA device is usable here; use --device cpu")
    libllvm = None
    if want == "cpu":
        if "drjit" in sys.modules and "DRJIT_LIBLLVM_PATH" not in os.environ:
            logger.warning("drjit was imported before init_mitsuba(); it may have picked an old libLLVM")
        libllvm = find_libllvm()
        os.environ["DRJIT_LIBLLVM_PATH"] = libllvm
    import mitsuba as mi  # imported here, after DRJIT_LIBLLVM_PATH is set

    variant = "cuda_ad_rgb" if want == "cuda" else "llvm_ad_rgb"
    mi.set_variant(variant)
    # Mitsuba warns once per render about non-manifold vertices of decimated or marching-cubes
    # garments (harmless for silhouette sampling) and prints the whole mesh each time
    mi.set_log_level(mi.LogLevel.Error)
    info = BackendInfo(variant=variant, device=want, libllvm=libllvm)
    _STATE["info"] = info
    logger.info("Mitsuba %s (%s)", variant, libllvm or "CUDA")
    return info
