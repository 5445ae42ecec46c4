"""The VIO smoother on real EuRoC V1_01 feature tracks + IMU (gtsam's eqvio replay file)."""

import json
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

from slam_app.datasets.tracks import read_eqvio_csv
from slam_app.errors import InputError

REPO = Path(__file__).resolve().parents[1]
EQVIO = Path(gtsam.__file__).parent / "Data" / "eqvio_processed_30s.csv"


def test_reader_extrinsic_matches_euroc_cam0():
    recording = read_eqvio_csv(EQVIO)
    assert len(recording.frames) == 601 and len(recording.imu) == 6001
    # T_ci of the replay file is EuRoC's cam0 T_BS (camera in the IMU frame)
    assert recording.T_imu_cam[:3, 3] == pytest.approx([-0.0216401454975, -0.064676986768, 0.00981073058949], abs=1e-9)
    assert recording.T_imu_cam[1, 0] == pytest.approx(0.999557249008, abs=1e-6)


def test_reader_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_eqvio_csv(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("row_type,t_abs,key,value\nmeta,,format_version,1\n")
    with pytest.raises(InputError, match="no imu"):
        read_eqvio_csv(bad)


def test_full_smoother_beats_both_ablations(shared_data, tmp_path):
    result = subprocess.run([sys.executable, str(REPO / "bench" / "vio_eqvio.py"), "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    numbers = json.loads((tmp_path / "vio_eqvio.json").read_text())
    full, vision, imu = (numbers[k]["ate_rmse_m"] for k in ("full", "vision_only", "imu_only"))
    assert full <= 0.10
    assert full < 0.5 * vision and full < 0.1 * imu
    for name in ("full_tum.txt", "vision_only_tum.txt", "imu_only_tum.txt"):
        lines = (tmp_path / name).read_text().splitlines()
        assert len(lines) == 301 and float(lines[0].split()[0]) > 1.4e9  # EuRoC time, seconds
    _check_exported_graph(tmp_path)


def _check_exported_graph(folder: Path) -> None:
    """The full smoother as pose-graph edges: one imu and one vio edge per keyframe step, positive
    definite information; vio edges carry the estimate's relative pose exactly, imu edges agree
    with it within their own uncertainty; the g2o file reads back with gtsam."""
    graph = json.loads((folder / "full_graph.json").read_text())
    nodes = {n["id"]: np.array(n["T_world_node"]) for n in graph["nodes"]}
    assert len(nodes) == 301
    chi2 = {"imu": [], "vio": []}
    for edge in graph["edges"]:
        information = np.array(edge["information_rot_trans"])
        assert edge["to"] == edge["from"] + 1 and np.all(np.linalg.eigvalsh(information) > 0)
        T_estimate = np.linalg.inv(nodes[edge["from"]]) @ nodes[edge["to"]]
        error = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(np.array(edge["T_from_to"])) @ T_estimate))
        chi2[edge["kind"]].append(error @ information @ error)
    assert len(chi2["imu"]) == len(chi2["vio"]) == 300
    assert max(chi2["vio"]) < 1e-12
    assert np.median(chi2["imu"]) < 5.3  # chi-square(6) median: the IMU agrees with the smoother
    factors, values = gtsam.readG2o(str(folder / "full_graph.g2o"), True)
    assert values.size() == 301 and factors.size() == 600
