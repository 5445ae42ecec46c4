"""glibc malloc's two thresholds fixed for the process, so that a long run's allocator does not
drift with the largest block it has freed.

By default glibc raises its mmap threshold (blocks above it are mmap'ed and unmapped on free)
to the size of any larger mmap'ed block that is freed, and its trim threshold (free memory
above it at the heap's top goes back to the system) to twice that. A checkpoint's pickling
buffers are such blocks, so where a run is in the allocator's states depends on when it last
wrote one, and the registration's many short-lived arrays pay for it (page faults on fresh
mappings, heap trims). Fixing both thresholds turns that off. ``bench/scale.py --allocator``
measures it, both ways in one run.

Set through ``mallopt`` (glibc only; other C libraries are left as they are), and never where
the environment sets the allocator already (``MALLOC_*_`` or ``GLIBC_TUNABLES``): that is
the user's choice.
"""

from __future__ import annotations

import ctypes
import os
import platform

M_TRIM_THRESHOLD = -1  # glibc's malloc.h
M_MMAP_THRESHOLD = -3
ENVIRONMENT_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_ARENA_MAX")


def environment_sets_malloc(environ: dict[str, str] | os._Environ) -> str | None:
    """The environment variable that already sets glibc malloc's behaviour, or None."""
    for name in ENVIRONMENT_SETTINGS:
        if name in environ:
            return name
    if "glibc.malloc." in environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES"
    return None


def fix_malloc_thresholds(mmap_threshold_bytes: int, trim_threshold_bytes: int) -> dict:
    """Fix glibc malloc's mmap and trim thresholds for this process; returns what was done, for
    metrics.json: ``{"fixed": True, ...the two values}`` or ``{"fixed": False, "reason": ...}``."""
    libc, _ = platform.libc_ver()
    if libc != "glibc":
        return {"fixed": False, "reason": f"not glibc ({libc or 'unknown C library'})"}
    preset = environment_sets_malloc(os.environ)
    if preset is not None:
        return {"fixed": False, "reason": f"the environment sets malloc ({preset})"}
    mallopt = ctypes.CDLL(None).mallopt
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    if not (mallopt(M_MMAP_THRESHOLD, mmap_threshold_bytes) and mallopt(M_TRIM_THRESHOLD, trim_threshold_bytes)):
        return {"fixed": False, "reason": "mallopt refused the values"}
    return {"fixed": True, "mmap_threshold_bytes": mmap_threshold_bytes, "trim_threshold_bytes": trim_threshold_bytes}
