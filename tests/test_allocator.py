"""glibc malloc's thresholds fixed for a run: what mallopt changes, seen through glibc's own
counters (mallinfo2's bytes in mmap'ed blocks), in fresh processes."""

import json
import platform
import subprocess
import sys

import pytest

from slam_app.pipelines.allocator import environment_sets_malloc

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc only")

CHILD = """
import ctypes, json, sys
from slam_app.pipelines.allocator import fix_malloc_thresholds

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
done = fix_malloc_thresholds(64 * 2**20, 2**30) if sys.argv[1] == "fix" else None
mapped = []
for size in (8 * 2**20, 4 * 2**20):  # a checkpoint-sized block freed, then a registration-sized one
    before = libc.mallinfo2().hblkhd
    block = libc.malloc(size)
    mapped.append(libc.mallinfo2().hblkhd - before >= size)
    libc.free(block)
print(json.dumps({"done": done, "mmapped": mapped}))
"""


def child(mode: str, env: dict | None = None) -> dict:
    result = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, check=True,
                            env=env)
    return json.loads(result.stdout)


def test_glibc_moves_its_threshold_with_a_freed_block_and_fixed_thresholds_keep_blocks_in_the_heap():
    import os

    clean = {k: v for k, v in os.environ.items() if environment_sets_malloc({k: v}) is None}
    # glibc's default: the first 8 MiB block is mmap'ed; freeing it raises the threshold, so the
    # 4 MiB block after it comes from the heap (the drift the fixed thresholds remove)
    assert child("default", clean)["mmapped"] == [True, False]
    fixed = child("fix", clean)
    assert fixed["done"] == {"fixed": True, "mmap_threshold_bytes": 64 * 2**20, "trim_threshold_bytes": 2**30}
    assert fixed["mmapped"] == [False, False]
    # an environment that sets malloc is the user's choice: left as it is
    preset = child("fix", {**clean, "MALLOC_MMAP_THRESHOLD_": "131072"})
    assert preset["done"] == {"fixed": False, "reason": "the environment sets malloc (MALLOC_MMAP_THRESHOLD_)"}
    assert preset["mmapped"] == [True, True]


def test_environment_settings_of_malloc_are_recognised():
    assert environment_sets_malloc({"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1"}) == "GLIBC_TUNABLES"
    assert environment_sets_malloc({"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX"}) is None
    assert environment_sets_malloc({"MALLOC_ARENA_MAX": "2"}) == "MALLOC_ARENA_MAX"
    assert environment_sets_malloc({"MALLOC_PERTURB_": "165"}) == "MALLOC_PERTURB_"
    assert environment_sets_malloc({"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"}) == "LD_PRELOAD"
    assert environment_sets_malloc({"PATH": "/bin", "LD_PRELOAD": "libfaketime.so"}) is None


def test_a_run_that_leaves_malloc_as_it_is_says_an_earlier_run_fixed_it():
    """mallopt cannot be undone: in a process where a run fixed the thresholds, a later run with
    ``run.malloc_thresholds_mb: null`` reports them fixed, by that run; a fresh process, not."""
    import os

    clean = {k: v for k, v in os.environ.items() if environment_sets_malloc({k: v}) is None}
    code = ("import json; from slam_app.pipelines.allocator import fix_malloc_thresholds, fixed_earlier; "
            "before = fixed_earlier(); fix_malloc_thresholds(2**25, 2**28); "
            "print(json.dumps([before, fixed_earlier()]))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=clean)
    before, after = json.loads(result.stdout)
    assert before is None
    assert after == {"fixed": True, "mmap_threshold_bytes": 2**25, "trim_threshold_bytes": 2**28,
                     "by": "an earlier run in this process"}
