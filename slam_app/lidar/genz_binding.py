"""genz-icp's pybind pieces, made quiet and single-threaded (``lidar/genz.py`` builds its
pipeline from them; the self-check's other-backend start registers with them).

genz-icp 0.3.2's registration prints a status screen to stdout on every call, with no switch
outside its pipeline class: the call runs with stdout (fd 1) pointed at /dev/null
(``quiet_stdout``). Its linear system is summed by TBB threads in whatever order they finish
(runs differ at 1e-15), and its thread count cannot be set (the pybind wrappers take
``max_num_threads`` and ignore it): TBB sizes its thread pool from the CPU affinity of the thread
that first uses it, so the first registration in the process runs pinned to one CPU
(``start_single_threaded``; its own statically linked TBB: KISS-ICP's is another), and every
later one is single-threaded and bit-reproducible.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

import numpy as np
from genz_icp.pybind import genz_icp_pybind as genz

__all__ = ["genz", "quiet_stdout", "start_single_threaded", "vectors"]


@contextmanager
def quiet_stdout():
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


_single_threaded = False


def start_single_threaded() -> None:
    """Size genz-icp's TBB pool to one thread: one tiny registration with this thread pinned to
    one CPU, then its affinity restored (see the module docstring)."""
    global _single_threaded
    if _single_threaded:
        return
    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cpus)})
    try:
        points = vectors(np.random.default_rng(0).uniform(-5.0, 5.0, (200, 3)))
        voxel_map = genz._VoxelHashMap(0.5, 100.0, 100.0, 0.2, 1)
        voxel_map._update(points, np.eye(4))
        with quiet_stdout():
            genz._Registration(5, 1e-4, 1)._align_points_to_map(points, voxel_map, np.eye(4), 1.0, 0.3)
    finally:
        os.sched_setaffinity(0, cpus)
    _single_threaded = True


def vectors(points: np.ndarray):
    return genz._Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
