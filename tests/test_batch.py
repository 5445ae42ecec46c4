"""`slam-app batch`: plans expand as written, runs are ordinary runs (the same trajectory as
`slam-app map` alone), a killed worker is retried, a bad recording fails alone, --resume reruns
only what did not complete, and the report opens in a browser."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from slam_app.batch.plan import parse_plan
from slam_app.config import load_config
from slam_app.errors import InputError
from tests.helpers import run_cli


def _plan(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "plan.yaml"
    path.write_text(text)
    return path


def test_a_plan_expands_crossed_and_zipped_sweeps_with_paths_from_the_plan_folder(tmp_path):
    text = """
recordings:
  - {name: a, path: rec_a, gt: gt.txt}
  - {name: b, path: /data/rec_b, max_frames: 10}
configurations:
  - {name: default}
  - name: grid
    set: {graph.enabled: false}
    sweep: {lidar.kiss.mapping.voxel_size: [0.5, 1.0], keyframes.distance_m: [1, 2]}
    recordings: [a]
  - name: pairs
    preset: kitti
    sweep: {lidar.kiss.mapping.voxel_size: [0.5, 1.0], keyframes.distance_m: [1, 2]}
    combine: zip
"""
    plan = parse_plan(text, tmp_path / "plan.yaml")
    names = [r.name for r in plan.runs]
    assert names == ["a-default", "b-default",
                     "a-grid-voxel_size=0.5-distance_m=1", "a-grid-voxel_size=0.5-distance_m=2",
                     "a-grid-voxel_size=1.0-distance_m=1", "a-grid-voxel_size=1.0-distance_m=2",
                     "a-pairs-voxel_size=0.5-distance_m=1", "a-pairs-voxel_size=1.0-distance_m=2",
                     "b-pairs-voxel_size=0.5-distance_m=1", "b-pairs-voxel_size=1.0-distance_m=2"]
    first = plan.runs[0]
    assert first.data == (tmp_path / "rec_a").resolve() and first.gt == (tmp_path / "gt.txt").resolve()
    assert plan.runs[1].data == Path("/data/rec_b") and plan.runs[1].max_frames == 10
    grid = plan.runs[2]
    assert grid.settings == {"graph.enabled": False, "lidar.kiss.mapping.voxel_size": 0.5,
                             "keyframes.distance_m": 1}
    assert plan.swept_keys == ["keyframes.distance_m", "lidar.kiss.mapping.voxel_size"]
    config = load_config(preset=plan.runs[7].preset, settings=plan.runs[7].settings)
    assert config.lidar.kiss.mapping.voxel_size == 1.0 and config.keyframes.distance_m == 2
    assert config == load_config(preset="kitti").model_copy(update={
        "lidar": config.lidar, "keyframes": config.keyframes})


@pytest.mark.parametrize("text, message", [
    ("recordings: []", "invalid plan at recordings"),
    ("recordings: [{name: a, path: x}, {name: a, path: y}]", "two recordings are named 'a'"),
    ("recordings: [{name: 'a b', path: x}]", "use letters, digits"),
    ("recordings: [{name: a, path: x}]\nconfigurations: [{name: c, recordings: [z]}]", "unknown recordings"),
    ("recordings: [{name: a, path: x}]\nconfigurations: [{name: c, combine: zip, sweep: {k.x: [1, 2], k.y: [1]}}]",
     "one length"),
    ("recordings: [{name: a, path: x}]\nname: '{nope}'", "may use {recording} and {configuration}"),
    ("recordings: [{name: a, path: x}]\nretries: -1", "invalid plan at retries"),
    ("recordings: [{name: a, path: x, max_frames: true}]", "invalid plan at recordings.0.max_frames"),
    ("recordings: [a, b", "not valid YAML"),
    ("recordings: [{name: a, path: x}]\nname: '../{recording}'", "is not a plain folder name"),
])
def test_a_bad_plan_is_one_line_naming_the_problem(tmp_path, text, message):
    with pytest.raises(InputError, match=message.replace("{", r"\{").replace("}", r"\}")) as error:
        parse_plan(text, tmp_path / "plan.yaml")
    assert "\n" not in error.value.one_line() and "plan.yaml" in error.value.one_line()


def test_settings_take_dotted_keys_and_refuse_unknown_ones():
    assert load_config(settings={"lidar.kiss.mapping.voxel_size": 0.7}).lidar.kiss.mapping.voxel_size == 0.7
    with pytest.raises(InputError, match="invalid config at lidar.kiss.mapping.voxl"):
        load_config(settings={"lidar.kiss.mapping.voxl": 0.7})


def test_without_ray_batch_says_how_to_install_it(tmp_path):
    plan = _plan(tmp_path, "recordings: [{name: a, path: x}]")
    code = ("import sys; sys.modules['ray'] = None; from slam_app.cli import main; "
            f"sys.argv = ['slam-app', 'batch', {str(plan)!r}, '--out', {str(tmp_path / 'out')!r}]; main()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 2 and 'pip install -e ".[distributed]"' in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "out").exists()


@pytest.mark.parametrize("plan_extra, options, message", [
    ("configurations: [{name: c, set: {lidar.voxl: 1}}]", [], "invalid config at lidar.voxl"),
    ("configurations: [{name: c, preset: nope}]", [], "unknown preset 'nope'"),
    ("resources: {num_cpus: 1000}", [], "a run reserves 1000 CPUs (plan resources:), this machine has"),
    ("", ["--address", "127.0.0.1:1"], "cannot reach the Ray cluster at 127.0.0.1:1"),
    ("", ["--address", "nowhere"], "expected host:port"),
])
def test_a_batch_that_cannot_start_says_why_before_starting_ray(tmp_path, plan_extra, options, message):
    plan = _plan(tmp_path, f"recordings: [{{name: a, path: {tmp_path}}}]\n{plan_extra}\n")
    result = run_cli("batch", plan, "--out", tmp_path / "out", *options)
    assert result.returncode == 2 and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "out").exists()


def test_view_refuses_a_point_budget_below_one(tmp_path):
    result = run_cli("view", tmp_path, "--point-budget", 0)
    assert result.returncode == 2 and "--point-budget must be at least 1" in result.stderr, result.stderr


def _start_batch(plan: Path, out: Path, *options) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "slam_app.cli", "batch", plan, "--out", out, *map(str, options)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "200"})


def _wait(condition, timeout: float = 180.0, what: str = "condition") -> None:
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _lock_pid(run_dir: Path) -> int | None:
    try:
        text = (run_dir / "LOCK").read_text().split()
    except OSError:
        return None
    return int(text[0]) if text and text[0].isdigit() else None


def _scans(run_dir: Path) -> int:
    path = run_dir / "trajectory_tum.txt"
    return len(path.read_text().splitlines()) if path.is_file() else 0


def test_a_batch_retries_a_killed_run_and_fails_a_bad_recording_alone(kitti_scans, tmp_path):
    plan = _plan(tmp_path, f"""
recordings:
  - {{name: kitti, path: {kitti_scans}, max_frames: 40}}
  - {{name: missing, path: {tmp_path / 'no_such_recording'}}}
configurations:
  - name: voxel
    sweep: {{lidar.kiss.mapping.voxel_size: [0.8, 1.2]}}
resources: {{num_cpus: 1, memory_gb: 1}}
retries: 2
""")
    out = tmp_path / "batch"
    process = _start_batch(plan, out, "--workers", 2)
    victim = out / "kitti-voxel-voxel_size=0.8"
    _wait(lambda: _lock_pid(victim) is not None and _scans(victim) >= 15, what="the first run to register 15 scans")
    os.kill(_lock_pid(victim), signal.SIGKILL)  # the worker process mapping that run
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 1, stderr  # one run failed
    rows = {row["name"]: row for row in json.loads((out / "results.json").read_text())["runs"]}
    assert set(rows) == {"kitti-voxel-voxel_size=0.8", "kitti-voxel-voxel_size=1.2",
                         "missing-voxel-voxel_size=0.8", "missing-voxel-voxel_size=1.2"}
    failed = rows["missing-voxel-voxel_size=0.8"]
    assert failed["status"] == "failed" and "no_such_recording" in failed["error"] and "\n" not in failed["error"]
    killed = rows["kitti-voxel-voxel_size=0.8"]
    assert killed["status"] == "complete" and killed["attempts"] == 2 and killed["scans"] == 40
    assert rows["kitti-voxel-voxel_size=1.2"]["status"] == "complete"
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 5 and "lidar.kiss.mapping.voxel_size" in csv_lines[0]
    # a batch run is an ordinary run: `slam-app map` with its config gives the same trajectory
    other = out / "kitti-voxel-voxel_size=1.2"
    alone = tmp_path / "alone"
    result = run_cli("map", kitti_scans, "--out", alone, "--config", other / "config.yaml", "--max-frames", 40)
    assert result.returncode == 0, result.stderr
    assert (alone / "trajectory_tum.txt").read_text() == (other / "trajectory_tum.txt").read_text()
    metrics = json.loads((alone / "metrics.json").read_text())
    assert rows["kitti-voxel-voxel_size=1.2"]["ate_rmse_m"] == metrics["evaluation"]["ate"]["rmse"]
    # the killed one resumed from its checkpoint to the trajectory of an uninterrupted run
    straight = tmp_path / "straight"
    result = run_cli("map", kitti_scans, "--out", straight, "--config", victim / "config.yaml", "--max-frames", 40)
    assert result.returncode == 0, result.stderr
    from slam_app.trajectory import read_tum

    np.testing.assert_allclose(read_tum(victim / "trajectory_tum.txt").poses,
                               read_tum(straight / "trajectory_tum.txt").poses, rtol=0, atol=1e-9)
    assert "ATE" in (out / "report.html").read_text() and list(out.glob("batch_*.png"))
    _report_in_chromium(out / "report.html", tmp_path)
    _batch_viewer_shows_every_complete_run(out)


def _batch_viewer_shows_every_complete_run(out: Path) -> None:
    import socket

    from slam_app.viewer.batch import BatchViewer

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    viewer = BatchViewer(out, "127.0.0.1", port)
    try:
        runs = {"kitti-voxel-voxel_size=0.8", "kitti-voxel-voxel_size=1.2"}
        assert set(viewer.layers) == {"map", "ground truth"} | runs and viewer.recording == "kitti"
        colors = {tuple(viewer.layers[name].colors[0, 0]) for name in runs}
        assert len(colors) == 2  # one colour per run
        assert all(toggle.value for toggle in viewer.toggles.values())
    finally:
        viewer.stop()


def _report_in_chromium(report: Path, tmp_path: Path) -> None:
    import shutil

    from tests.test_viewer import CHROMIUM, CHROMIUM_ARGS, _ci, _coloured_fraction

    if not shutil.which(CHROMIUM):
        if _ci():
            pytest.fail(f"{CHROMIUM} not installed")
        pytest.skip(f"{CHROMIUM} not installed")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 1600})
        page.goto(report.as_uri())
        page.locator("#runs th", has_text="ATE m").click()  # sort by ATE: failed runs (no ATE) last
        names = page.locator("#runs tbody tr td:first-child").all_inner_texts()
        assert names[-1].startswith("missing-") and names[0].startswith("kitti-"), names
        page.locator("img").first.wait_for()
        shot = tmp_path / "report.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert _coloured_fraction(shot, 1280) > 0.02


def test_resume_after_an_interrupted_batch_reruns_only_what_did_not_complete(kitti_scans, tmp_path):
    plan = _plan(tmp_path, f"""
recordings: [{{name: kitti, path: {kitti_scans}, max_frames: 30}}]
configurations: [{{name: v, sweep: {{lidar.kiss.mapping.voxel_size: [0.8, 1.2]}}}}]
resources: {{num_cpus: 1, memory_gb: 1}}
""")
    out = tmp_path / "batch"
    process = _start_batch(plan, out, "--workers", 1)
    first, second = out / "kitti-v-voxel_size=0.8", out / "kitti-v-voxel_size=1.2"
    _wait(lambda: (first / "metrics.json").is_file() and not (first / "INCOMPLETE").exists()
          and _scans(second) >= 5, what="the first run to complete and the second to start")
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130 and "--resume" in stderr, stderr
    summary = json.loads((out / "results.json").read_text())
    assert summary["status"] == "interrupted"
    assert [r["status"] for r in summary["runs"]] == ["complete", "interrupted"]
    kept = (first / "metrics.json").stat().st_mtime_ns
    result = run_cli("batch", tmp_path / "plan.yaml", "--out", out)
    assert result.returncode == 2 and "pass --resume" in result.stderr, result.stderr
    result = run_cli("batch", tmp_path / "plan.yaml", "--out", out, "--resume", "--workers", 1)
    assert result.returncode == 0, result.stderr
    assert (first / "metrics.json").stat().st_mtime_ns == kept  # not run again
    summary = json.loads((out / "results.json").read_text())
    assert summary["status"] == "complete" and summary["runs_skipped_complete"] == 1
    assert [r["status"] for r in summary["runs"]] == ["complete", "complete"]
