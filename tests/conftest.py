"""Shared fixtures. Real data comes from ../shared/data (or $SLAM_APP_DATA) through
``shared_data``; under CI=true a missing folder fails the test instead of skipping it.

Two tiers: every test that takes ``shared_data`` (directly or through another fixture) is
marked ``data``, every test that simulates a sequence ``sim`` (in its module); the rest is the
fast unit tier, ``python -m pytest -q -m "not data and not sim"`` (under a minute)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.helpers import run_cli

REPO = Path(__file__).resolve().parents[1]


#: Session fixtures too costly to make on both xdist workers: the modules that use one run on
#: one worker, as one group.
COSTLY_SESSION_FIXTURES = ("livox_run",)


def pytest_collection_modifyitems(config, items) -> None:
    """Marks ``data``; groups the tests for ``pytest -n 2 --dist loadgroup`` (the README's
    command): each module is a group (its module fixtures are made once), the modules that share
    a costly session fixture one group; the groups holding a ``slow`` test are handed out first,
    then those sharing a costly fixture (the longest work starts first, not last on one worker)."""
    modules: dict[str, list] = {}
    for item in items:
        if "shared_data" in item.fixturenames:
            item.add_marker(pytest.mark.data)
        modules.setdefault(str(item.path), []).append(item)
    slow_groups = set()
    for path, module_items in modules.items():
        fixtures = {name for item in module_items for name in item.fixturenames}
        group = next((name for name in COSTLY_SESSION_FIXTURES if name in fixtures), Path(path).stem)
        for item in module_items:
            item.add_marker(pytest.mark.xdist_group(group))
        if any(item.get_closest_marker("slow") for item in module_items):
            slow_groups.add(group)
    group_of = {item.nodeid: item.get_closest_marker("xdist_group").args[0] for item in items}
    items.sort(key=lambda item: (group_of[item.nodeid] not in slow_groups,  # stable: order kept within
                                 group_of[item.nodeid] not in COSTLY_SESSION_FIXTURES))


def _data_root() -> Path:
    env = os.environ.get("SLAM_APP_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = _data_root()
    if not (root / "README.md").is_file():
        message = f"real test data not found at {root} (set SLAM_APP_DATA)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message)
        pytest.skip(message)
    return root


@pytest.fixture(scope="session")
def kitti_scans(shared_data: Path) -> Path:
    return shared_data / "kitti_hdl64_101"


@pytest.fixture(scope="session")
def livox_run(shared_data: Path, tmp_path_factory) -> Path:
    """The real Livox loop mapped once per test session with no preset and no config (the
    sensor profile chooses), against its reference (in process: the run's metrics are what the
    tests read)."""
    from slam_app.config import DatasetConfig, load_config
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.lidar import run_mapping
    from slam_app.session import RunDirectory

    folder = shared_data / "livox_avia_hku_loop"
    config = load_config()
    config.dataset = DatasetConfig(gt_path=str(folder / "optimized_poses.txt"))
    run = RunDirectory.create(tmp_path_factory.mktemp("livox") / "plain")
    run_mapping(open_dataset(folder, config.dataset), config, run)
    return run.path


@pytest.fixture(scope="session")
def kitti_run(kitti_scans: Path, tmp_path_factory) -> Path:
    """`slam-app map` over all 101 real KITTI scans, once per test session."""
    out = tmp_path_factory.mktemp("runs") / "kitti"
    result = run_cli("map", kitti_scans, "--out", out)
    assert result.returncode == 0, result.stderr
    return out
