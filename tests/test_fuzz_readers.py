"""Fuzzing the readers at the data boundary (hypothesis, fixed seed, small budget): valid files
made here, then truncated, byte-flipped or poisoned with NaN / Inf / 1e300 / negative counts.
A reader either returns or raises InputError (ScanError is one) with one line: never any other
exception. ``SLAM_APP_FUZZ_EXAMPLES`` raises the budget (bench/fuzz_readers.py runs it longer)."""

from __future__ import annotations

import functools
import os
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_app.config import dump_config, load_config
from slam_app.datasets.base import read_times_file
from slam_app.datasets.euroc import read_csv_rows
from slam_app.datasets.kitti_calib import read_kitti_calib
from slam_app.datasets.pointcloud_io import read_cloud
from slam_app.datasets.scan_checks import make_scan
from slam_app.errors import InputError
from slam_app.graph.io import format_g2o
from slam_app.graph.optimize import load_g2o
from slam_app.graph.pose_graph import Edge
from slam_app.mapping import write_cloud
from slam_app.trajectory import Trajectory, format_kitti, format_tum, read_trajectory
from tests.helpers import write_pcd

EXAMPLES = int(os.environ.get("SLAM_APP_FUZZ_EXAMPLES", "25"))
POISON = ["nan", "inf", "-inf", "1e300", "-1e300", "-1", "0", "-7", "1e-320", "x"]
NUMBER = re.compile(rb"-?\d+(\.\d+)?(e[-+]?\d+)?")


def _poses(n: int = 6) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 0.5
    c, s = np.cos(0.1 * np.arange(n)), np.sin(0.1 * np.arange(n))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    return poses


def _cloud(n: int = 64) -> np.ndarray:
    return np.random.default_rng(0).uniform(-20, 20, (n, 3))


def _seed_files(folder: Path) -> dict[str, Path]:
    """One valid file per format."""
    files = {}
    xyz = _cloud().astype(np.float32)
    columns = [("x", "<f4", xyz[:, 0]), ("y", "<f4", xyz[:, 1]), ("z", "<f4", xyz[:, 2]),
               ("intensity", "<f4", np.linspace(0, 1, len(xyz), dtype=np.float32)),
               ("t", "<u4", np.arange(len(xyz), dtype=np.uint32) * 1000),
               ("ring", "<u2", (np.arange(len(xyz)) % 16).astype(np.uint16))]
    for encoding in ("ascii", "binary", "binary_compressed"):
        files[f"pcd_{encoding}"] = folder / f"{encoding}.pcd"
        write_pcd(files[f"pcd_{encoding}"], columns, encoding)
    for suffix in ("ply", "las"):
        files[suffix] = folder / f"cloud.{suffix}"
        write_cloud(files[suffix], _cloud())
    poses = _poses()
    edges = [Edge(k, k + 1, "odometry", np.linalg.inv(poses[k]) @ poses[k + 1], np.eye(6) * 50) for k in range(5)]
    files["g2o"] = folder / "graph.g2o"
    files["g2o"].write_text(format_g2o(dict(enumerate(poses)), edges))
    trajectory = Trajectory(np.arange(6) * 0.1, poses)
    files["tum"] = folder / "traj_tum.txt"
    files["tum"].write_text(format_tum(trajectory))
    files["kitti"] = folder / "traj_kitti.txt"
    files["kitti"].write_text(format_kitti(trajectory))
    files["times"] = folder / "times.txt"
    files["times"].write_text("".join(f"{0.1 * k:.6e}\n" for k in range(6)))
    files["calib"] = folder / "calib.txt"
    P = "7.0e+02 0.0 6.0e+02 0.0 0.0 7.0e+02 1.8e+02 0.0 0.0 0.0 1.0 0.0"
    Tr = "0.0 -1.0 0.0 -0.01 0.0 0.0 -1.0 -0.07 1.0 0.0 0.0 -0.27"
    files["calib"].write_text("".join(f"P{k}: {P}\n" for k in range(4)) + f"Tr: {Tr}\n")
    files["euroc_csv"] = folder / "data.csv"
    files["euroc_csv"].write_text("#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z\n" + "".join(
        f"{1403715273262142976 + 5000000 * k},0.01,-0.02,0.03,9.7,0.1,-0.2\n" for k in range(8)))
    files["config"] = folder / "config.yaml"
    files["config"].write_text(dump_config(load_config()))
    return files


def _read(kind: str, path: Path) -> None:
    if kind.startswith("pcd") or kind in ("ply", "las"):
        make_scan(read_cloud(path), 0, 100.0, str(path))
    elif kind == "g2o":
        load_g2o(path)
    elif kind in ("tum", "kitti"):
        read_trajectory(path, stamps=np.arange(6) * 0.1 if kind == "kitti" else None)
    elif kind == "times":
        read_times_file(path, 6)
    elif kind == "calib":
        read_kitti_calib(path)
    elif kind == "euroc_csv":
        read_csv_rows(path, 7)
    else:
        load_config(path)


@functools.lru_cache(maxsize=1)
def seeds() -> dict[str, bytes]:
    """The valid files' bytes (made once; not a fixture, so that hypothesis does not print them)."""
    with tempfile.TemporaryDirectory() as folder:
        files = _seed_files(Path(folder))
        for kind, path in files.items():  # every seed is valid as made
            _read(kind, path)
        return {kind: path.read_bytes() for kind, path in files.items()}


def _mutate(data: bytes, how: str, position: float, value: int, poison: str) -> bytes:
    at = int(position * max(len(data) - 1, 0))
    if how == "truncate":
        return data[:at]
    if how == "flip":
        return data[:at] + bytes([data[at] ^ (1 << (value % 8))]) + data[at + 1:] if data else data
    numbers = list(NUMBER.finditer(data))
    if not numbers:
        return data
    match = numbers[int(position * (len(numbers) - 1))]
    return data[:match.start()] + poison.encode() + data[match.end():]


KINDS = ["pcd_ascii", "pcd_binary", "pcd_binary_compressed", "ply", "las", "g2o", "tum", "kitti", "times",
         "calib", "euroc_csv", "config"]


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=EXAMPLES, derandomize=True, deadline=None)
@given(how=st.sampled_from(["truncate", "flip", "poison"]), position=st.floats(0, 1), value=st.integers(0, 255),
       poison=st.sampled_from(POISON))
def test_a_damaged_file_is_read_or_refused_in_one_line(kind, how, position, value, poison):
    data = _mutate(seeds()[kind], how, position, value, poison)
    suffix = {"pcd_ascii": ".pcd", "pcd_binary": ".pcd", "pcd_binary_compressed": ".pcd", "ply": ".ply",
              "las": ".las", "g2o": ".g2o", "config": ".yaml"}.get(kind, ".txt")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"damaged{suffix}"
        path.write_bytes(data)
        try:
            _read(kind, path)
        except InputError as error:
            assert "\n" not in error.one_line()
