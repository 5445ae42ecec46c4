"""The VIO smoother on real EuRoC V1_01 feature tracks + IMU (gtsam's eqvio replay file)."""

import json
import subprocess
import sys
from pathlib import Path

import gtsam
import pytest

from slam_app.errors import InputError
from slam_app.vio.tracks import read_eqvio_csv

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
