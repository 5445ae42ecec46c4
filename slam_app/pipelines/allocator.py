"""glibc malloc's two thresholds fixed for the process, so that a long run's allocator does not
drift with the largest block it has freed.

By default glibc raises its mmap threshold (blocks above it are mmap'ed and unmapped on free)
to the size of any larger mmap'ed block that is freed, and its trim threshold (free memory
above it at the heap's top goes back to the system) to twice that. A checkpoint's pickling
buffers are such blocks, so where a run is in the allocator's states depends on when it last
wrote one, and the registration's many short-lived arrays pay for it (page faults on fresh
mappings, heap trims). Fixing both thresholds turns that off. ``bench/scale.py --variants
defaults glibc-malloc`` measures it, both ways side by side.

Set through ``mallopt`` (glibc only; other C libraries are left as they are), for the whole
process and for good (``mallopt`` cannot be undone: a later run in the same process, a test's or
a batch worker's, finds them fixed), and never where the environment chooses the allocator
already (a ``MALLOC_*`` variable, ``GLIBC_TUNABLES``' malloc settings, a preloaded allocator):
that is the user's choice.
"""

from __future__ import annotations

import ctypes
import os
import platform
from collections.abc import Mapping

M_TRIM_THRESHOLD = -1  # glibc's malloc.h
M_MMAP_THRESHOLD = -3
_fixed: dict[str, int] = {}  # the thresholds this process's malloc has been given


def environment_sets_malloc(environ: Mapping[str, str]) -> str | None:
    """What in the environment already chooses glibc malloc's behaviour, or None."""
    for name in environ:
        if name.startswith("MALLOC_"):
            return name
    if "glibc.malloc." in environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES"
    if "malloc" in environ.get("LD_PRELOAD", ""):  # jemalloc, tcmalloc, mimalloc
        return "LD_PRELOAD"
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
    if not mallopt(M_MMAP_THRESHOLD, mmap_threshold_bytes):
        return {"fixed": False, "reason": "mallopt refused the mmap threshold"}
    _fixed["mmap_threshold_bytes"] = mmap_threshold_bytes  # glibc's thresholds move no more from here
    if not mallopt(M_TRIM_THRESHOLD, trim_threshold_bytes):
        return {"fixed": False, "reason": "mallopt refused the trim threshold (the mmap threshold is fixed)"}
    _fixed["trim_threshold_bytes"] = trim_threshold_bytes
    return {"fixed": True, **_fixed}


def fixed_earlier() -> dict | None:
    """For a run that leaves malloc as it is: the thresholds an earlier run of this process
    fixed (they stay), or None."""
    return {"fixed": True, **_fixed, "by": "an earlier run in this process"} if _fixed else None
