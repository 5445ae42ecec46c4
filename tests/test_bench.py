"""The benchmark runner works and lists every pipeline that exists."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_run_all_quick_lists_every_pipeline(shared_data, tmp_path):
    result = subprocess.run([sys.executable, str(REPO / "bench" / "run_all.py"), "--quick", "--datasets",
                             "kitti_hdl64_101", "pose_graphs", "--max-scans", "15", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    report = json.loads(next(tmp_path.glob("*.json")).read_text())
    pipelines = {r["pipeline"] for r in report["rows"]}
    assert {"plain-kiss", "kiss", "kiss+loops", "pgo", "loam", "hybrid", "vio", "vio imu-only"} <= pipelines
    rows = {r["pipeline"]: r for r in report["rows"] if r["dataset"] == "kitti_hdl64_101"}
    assert rows["kiss"]["scans"] == 15
    assert rows["kiss"]["ate_rmse_m"] <= 0.15 and rows["plain-kiss"]["ate_rmse_m"] <= 0.15
    table = next(tmp_path.glob("*.md")).read_text()
    assert "| kitti_hdl64_101 | kiss+loops |" in table and "pose_graphs/parking-garage" in table
