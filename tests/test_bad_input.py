"""Every bad-input case: one line naming the file and the problem, exit code 2, no traceback;
a few bad scans in a long sequence are skipped and counted."""

import json
from pathlib import Path

import laspy
import numpy as np
import pytest

from tests.helpers import run_cli, write_pcd


@pytest.fixture(scope="module")
def real_points(kitti_scans):
    las = laspy.read(kitti_scans / "scans" / "000000.laz")
    return np.c_[las.x, las.y, las.z]


def _assert_clean_error(result, *needles: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr and "Traceback" not in result.stdout
    error_lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(error_lines) == 1, result.stderr
    for needle in needles:
        assert needle in error_lines[0], error_lines[0]


def _pcd(path: Path, points: np.ndarray, times: np.ndarray | None = None) -> Path:
    fields = [("x", "<f4", points[:, 0]), ("y", "<f4", points[:, 1]), ("z", "<f4", points[:, 2])]
    if times is not None:
        fields.append(("t", "<f4", times))
    write_pcd(path, fields, "binary")
    return path


def test_missing_path(tmp_path):
    _assert_clean_error(run_cli("map", tmp_path / "nope", "--out", tmp_path / "o"), "nope", "no such file")


def test_unreadable_scan(tmp_path):
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "000000.pcd").write_bytes(b"\x89PNG\r\n not a point cloud")
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "000000.pcd", "no DATA line")
    assert (tmp_path / "o" / "INCOMPLETE").exists()
    assert json.loads((tmp_path / "o" / "metrics.json").read_text())["status"] == "failed"


def test_truncated_scan(tmp_path, kitti_scans):
    data = (kitti_scans / "scans" / "000000.laz").read_bytes()
    (tmp_path / "000000.laz").write_bytes(data[: len(data) // 3])
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "000000.laz", "unreadable LAS/LAZ")


def test_truncated_bin(tmp_path, real_points):
    raw = np.c_[real_points, np.zeros(len(real_points))].astype(np.float32).tobytes()
    (tmp_path / "0.bin").write_bytes(raw[:-3])
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "0.bin", "truncated")


def test_empty_scan(tmp_path):
    _pcd(tmp_path / "0.pcd", np.empty((0, 3)))
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "0.pcd", "empty scan")


def test_all_nan_scan(tmp_path, real_points):
    _pcd(tmp_path / "0.pcd", np.full_like(real_points[:1000], np.nan))
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "0.pcd", "NaN")


def test_timestamps_going_backwards(tmp_path, kitti_scans):
    for i in range(3):
        (tmp_path / f"{i}.laz").write_bytes((kitti_scans / "scans" / f"{i:06d}.laz").read_bytes())
    (tmp_path / "times.txt").write_text("0.0\n0.2\n0.1\n")
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "times.txt", "backwards")
    assert not (tmp_path / "o").exists()


def test_all_point_times_equal_does_not_abort(tmp_path, real_points):
    """KISS-ICP would abort the process (SIGABRT in Sophus) on these; we stop with a message."""
    for i in range(2):
        _pcd(tmp_path / f"{i}.pcd", real_points[::4] + [0.5 * i, 0, 0], np.full(len(real_points[::4]), 0.05))
    _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o"), "0.pcd", "per-point times are equal")
    config = tmp_path / "nodeskew.yaml"
    config.write_text("lidar:\n  deskew: false\n")
    result = run_cli("map", tmp_path, "--out", tmp_path / "o2", "--config", config)
    assert result.returncode == 0, result.stderr


def test_bad_config(tmp_path, kitti_scans):
    config = tmp_path / "c.yaml"
    config.write_text("lidar:\n  max_rnage: 50\n")
    _assert_clean_error(run_cli("map", kitti_scans, "--out", tmp_path / "o", "--config", config),
                        "c.yaml", "lidar.max_rnage")


def test_existing_output_is_not_overwritten(tmp_path, kitti_scans):
    out = tmp_path / "o"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    _assert_clean_error(run_cli("map", kitti_scans, "--out", out, "--max-frames", 2), "not empty")
    _assert_clean_error(run_cli("map", kitti_scans, "--out", out, "--max-frames", 2, "--overwrite"),
                        "not a slam_app run")
    assert (out / "precious.txt").read_text() == "keep me"


def test_few_bad_scans_are_skipped_and_counted(tmp_path, kitti_scans):
    for i in range(20):
        data = (kitti_scans / "scans" / f"{i:06d}.laz").read_bytes()
        if i in (7, 13):
            data = data[:5000]
        (tmp_path / f"{i:06d}.laz").write_bytes(data)
    result = run_cli("map", tmp_path, "--out", tmp_path / "o")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["frames"]["skipped"] == 2 and metrics["frames"]["registered"] == 18
    assert [Path(s["source"]).name for s in metrics["skipped_scans"]] == ["000007.laz", "000013.laz"]
    assert "skipping scan" in result.stderr
    # the skipped scans leave a gap in the trajectory, not a wrong pose
    tum = np.loadtxt(tmp_path / "o" / "trajectory_tum.txt")
    assert 0.7 not in np.round(tum[:, 0], 6) and len(tum) == 18


def test_overwrite_never_deletes_the_input(tmp_path, kitti_scans):
    """A folder that looks like a run (a metrics.json) and holds the recording, or is the
    recording: --overwrite refuses both and nothing is deleted."""
    parent = tmp_path / "p"
    recording = parent / "scans"
    recording.mkdir(parents=True)
    for i in range(3):
        (recording / f"{i:06d}.laz").write_bytes((kitti_scans / "scans" / f"{i:06d}.laz").read_bytes())
    (parent / "metrics.json").write_text("{}")
    (recording / "metrics.json").write_text("{}")
    for out in (parent, recording):
        _assert_clean_error(run_cli("map", recording, "--out", out, "--overwrite"), "is or contains the input")
    assert sorted(p.name for p in recording.iterdir()) == ["000000.laz", "000001.laz", "000002.laz", "metrics.json"]


def test_an_output_that_cannot_be_created_is_one_line(tmp_path, kitti_scans):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _assert_clean_error(run_cli("map", kitti_scans, "--out", blocker / "run", "--max-frames", 2),
                        "cannot create the run directory")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    _assert_clean_error(run_cli("map", kitti_scans, "--out", tmp_path / "dangling", "--max-frames", 2),
                        "dangling symbolic link")


def _pcd_text(path: Path, header_edit, points: int = 30) -> Path:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-10, 10, (points, 3)).astype(np.float32)
    write_pcd(path, [("x", "<f4", xyz[:, 0]), ("y", "<f4", xyz[:, 1]), ("z", "<f4", xyz[:, 2])], "ascii")
    path.write_text(header_edit(path.read_text()))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("POINTS 30", "POINTS -1"), "negative or zero count"),
    (lambda t: t.replace("WIDTH 30", "WIDTH 29"), "POINTS 30 but WIDTH x HEIGHT = 29"),
    (lambda t: t.replace("FIELDS x y z", "FIELDS x y x"), "lists field 'x' more than once"),
    (lambda t: t.replace("POINTS 30", "POINTS 0").replace("WIDTH 30", "WIDTH 0"), "the PCD header says 0 points"),
])
def test_bad_pcd_headers_are_scan_errors(tmp_path, edit, message):
    from slam_app.datasets.pointcloud_io import read_cloud
    from slam_app.errors import ScanError

    with pytest.raises(ScanError, match=message):
        read_cloud(_pcd_text(tmp_path / "s.pcd", edit))


def test_one_bad_header_or_a_one_point_scan_in_a_sequence_is_skipped(tmp_path, kitti_scans):
    for i in range(20):
        (tmp_path / f"{i:06d}.laz").write_bytes((kitti_scans / "scans" / f"{i:06d}.laz").read_bytes())
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i in range(20):
        if i == 5:
            _pcd_text(folder / f"{i:06d}.pcd", lambda t: t.replace("FIELDS x y z", "FIELDS x y x"))
        elif i == 9:
            same = np.tile(np.array([[1.0, 2.0, 3.0]], dtype=np.float32), (500, 1))
            write_pcd(folder / f"{i:06d}.pcd", [(a, "<f4", same[:, k]) for k, a in enumerate("xyz")], "binary")
        else:
            las = laspy.read(tmp_path / f"{i:06d}.laz")
            xyz = np.c_[las.x, las.y, las.z].astype(np.float32)
            write_pcd(folder / f"{i:06d}.pcd", [(a, "<f4", xyz[:, k]) for k, a in enumerate("xyz")], "binary")
    (folder / "extra.laz").write_bytes((tmp_path / "000000.laz").read_bytes())
    result = run_cli("map", folder, "--out", tmp_path / "o", "--verbose")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["frames"]["skipped"] == 2 and metrics["frames"]["registered"] == 18
    reasons = " ".join(s["reason"] for s in metrics["skipped_scans"])
    assert "more than once" in reasons and "the same point" in reasons
    assert metrics["dataset"]["ignored_files"] == {".laz": 1} and "mixes scan formats" in result.stderr


def test_bad_calibration_stops_before_the_first_scan(tmp_path, kitti_scans):
    for i in range(3):
        (tmp_path / f"{i:06d}.laz").write_bytes((kitti_scans / "scans" / f"{i:06d}.laz").read_bytes())
    (tmp_path / "poses.txt").write_text("\n".join((kitti_scans / "poses.txt").read_text().splitlines()[:3]) + "\n")
    lines = (kitti_scans / "calib.txt").read_text().splitlines()
    for bad, message in (("nan", "Tr holds NaN or Inf"), ("x", "Tr is not a list of numbers")):
        tr = next(i for i, line in enumerate(lines) if line.startswith("Tr"))
        edited = lines.copy()
        edited[tr] = "Tr: " + " ".join([bad] + edited[tr].split()[2:])
        (tmp_path / "calib.txt").write_text("\n".join(edited) + "\n")
        _assert_clean_error(run_cli("map", tmp_path, "--out", tmp_path / "o", "--gt", tmp_path / "poses.txt"),
                            f"calib.txt:{tr + 1}", message)
        assert not (tmp_path / "o").exists()


def test_bad_start_leaves_no_run_directory(tmp_path, kitti_scans):
    _assert_clean_error(run_cli("map", kitti_scans, "--out", tmp_path / "o", "--start", "500"), "past the last of 101")
    assert not (tmp_path / "o").exists()


def test_eval_refuses_a_binary_or_zero_quaternion_reference(kitti_run, tmp_path):
    binary = tmp_path / "gt.bin"
    binary.write_bytes(bytes(range(256)) * 4)
    _assert_clean_error(run_cli("eval", kitti_run, "--gt", binary), "gt.bin", "not a text file")
    zero = tmp_path / "zero.txt"
    rows = (kitti_run / "groundtruth_tum.txt").read_text().splitlines()
    rows[4] = " ".join(rows[4].split()[:4] + ["0", "0", "0", "0"])
    zero.write_text("\n".join(rows) + "\n")
    _assert_clean_error(run_cli("eval", kitti_run, "--gt", zero), "row 5 of the poses has a zero quaternion")
