"""The viewer: scene building units, and an end-to-end check in a real headless chromium."""

import json
import shutil
import socket
import time

import numpy as np
import pytest

from slam_app.viewer.scene import EDGE_COLORS, budget_downsample, edge_segments
from tests.helpers import run_cli

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run", "--disable-sync"]


def test_budget_downsample_keeps_extent(kitti_scans):
    import laspy

    las = laspy.read(kitti_scans / "scans" / "000000.laz")
    points = np.c_[las.x, las.y, las.z]
    reduced, voxel = budget_downsample(points, 10_000)
    assert len(reduced) <= 10_000 and voxel > 0
    # one point per voxel: the bounding box shrinks by at most a voxel per side
    assert np.all(reduced.min(axis=0) - points.min(axis=0) <= voxel + 1e-9)
    assert np.all(points.max(axis=0) - reduced.max(axis=0) <= voxel + 1e-9)
    same, none = budget_downsample(points[:100], 10_000)
    assert len(same) == 100 and none == 0.0


def test_edge_colours_by_kind_and_acceptance():
    poses = {i: np.eye(4) for i in range(4)}
    for i in range(4):
        poses[i][0, 3] = float(i)
    graph = {"edges": [
        {"from": 0, "to": 1, "kind": "odometry", "accepted": True},
        {"from": 1, "to": 2, "kind": "odometry", "accepted": True},
        {"from": 0, "to": 3, "kind": "loop", "accepted": True},
        {"from": 1, "to": 3, "kind": "loop", "accepted": False},
        {"from": 2, "to": 3, "kind": "imu", "accepted": True},
    ]}
    layers = edge_segments(graph, poses)
    assert set(layers) == {"odometry", "loop", "loop_rejected", "imu"}
    segments, colors = layers["odometry"]
    assert segments.shape == (2, 2, 3) and np.all(colors == EDGE_COLORS["odometry"])
    assert np.all(layers["loop_rejected"][1] == EDGE_COLORS["loop_rejected"])
    assert EDGE_COLORS["loop"] != EDGE_COLORS["loop_rejected"]
    np.testing.assert_allclose(layers["loop"][0][0], [[0, 0, 0], [3, 0, 0]])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _coloured_fraction(png_path, width: int) -> float:
    import matplotlib.image as mpimg

    image = mpimg.imread(png_path)[:, :width, :3]
    background = np.all(image > 0.97, axis=2)
    return float(1.0 - background.mean())


def test_viewer_in_headless_chromium(kitti_scans, tmp_path):
    if not shutil.which(CHROMIUM):
        message = f"{CHROMIUM} not installed (.ci/run installs Debian's chromium)"
        if _ci():
            pytest.fail(message)  # under CI=true a missing browser is a failure, never a skip
        pytest.skip(message)
    from playwright.sync_api import sync_playwright

    from slam_app.config import load_config
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.lidar import run_mapping
    from slam_app.session import RunDirectory
    from slam_app.viewer.app import RunViewer

    run = RunDirectory.create(tmp_path / "run")
    run_mapping(open_dataset(kitti_scans), load_config(), run, max_frames=30)
    port = _free_port()
    started = time.perf_counter()
    viewer = RunViewer(run.path, "127.0.0.1", port)
    build_s = time.perf_counter() - started
    assert (run.path / "report.html").is_file()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"http://127.0.0.1:{port}")
            page.get_by_text("Connected").wait_for(timeout=60_000)
            time.sleep(5)
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            body = page.inner_text("body")
            for layer in ("map", "trajectory: optimised", "trajectory: ground truth", "graph: odometry",
                          "keyframes", "selected scan", "ATE rmse (SE3)"):
                assert layer in body, layer
            with_map = _coloured_fraction(shot, 900)
            assert with_map > 0.05, with_map

            viewer.toggles["map"].value = False  # as a click on the layer toggle does
            viewer.layers["map"].visible = False
            time.sleep(3)
            page.screenshot(path=str(tmp_path / "viewer_no_map.png"))
            assert _coloured_fraction(tmp_path / "viewer_no_map.png", 900) < 0.5 * with_map

            slider_box = page.locator("input[type=text]").first
            slider_box.fill("7")
            slider_box.press("Enter")
            page.wait_for_function(
                "() => [...document.querySelectorAll('input')].some(i => i.value.startsWith('keyframe 7 '))",
                timeout=20_000)
            assert viewer.selected == 7
            browser.close()
        json.dumps({"build_s": build_s})
        shutil.copy(shot, run.path / "viewer_screenshot.png")
    finally:
        viewer.stop()


def _ci() -> bool:
    import os

    return os.environ.get("CI", "").lower() == "true"


def test_the_viewer_binds_the_port_asked_for_or_says_why(kitti_run):
    from slam_app.errors import InputError
    from slam_app.viewer.server import check_address

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(InputError, match=f"port {port} on 127.0.0.1 is taken"):
            check_address("127.0.0.1", port)
        result = run_cli("view", kitti_run, "--port", str(port), timeout=60)
        assert result.returncode == 2 and f"port {port} on 127.0.0.1 is taken" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    for args, message in ((["--port", "70000"], "not a TCP port"), (["--host", "203.0.113.7"], "cannot serve on")):
        result = run_cli("view", kitti_run, *args, timeout=60)
        assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr


def test_a_missing_keyframe_file_is_one_line_for_view_and_export(kitti_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(kitti_run, run)
    (run / "keyframes" / "000003.npy").unlink()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    for args in (["view", run, "--port", str(port)], ["export", run, "--format", "ply", "--out", tmp_path / "m.ply"]):
        result = run_cli(*args, timeout=120)
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        assert "000003.npy: keyframe scan listed in keyframes/index.json is missing" in result.stderr, result.stderr


def test_the_metrics_panel_shows_what_the_odometry_self_check_did():
    from slam_app.viewer.report import metric_rows

    check = {"checked": 5, "reasons": {"motion jump": 4, "inlier drop": 2},
             "kept": {"scan to scan": 3, "prediction": 2}}
    metrics = {"status": "complete", "frames": {"registered": 314, "keyframes": 149},
               "odometry": {"kind": "loam", "self_check": check}}
    rows = dict(metric_rows(metrics))
    assert rows["odometry self-check"] == ("5 checked (4 motion jump, 2 inlier drop); "
                                           "kept: scan to scan 3, prediction 2")
    assert "odometry self-check" not in dict(metric_rows({"odometry": {"kind": "kiss"}}))
