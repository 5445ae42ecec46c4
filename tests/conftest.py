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
#: one worker, as one group. (``kitti_run``, 101 KITTI scans mapped in about 14 s, is made on
#: both: its users span eight modules, which as one group would leave one worker most of the suite.)
COSTLY_SESSION_FIXTURES = ("livox_run",)


def pytest_collection_modifyitems(config, items) -> None:
    """Marks ``data``; groups the tests for ``pytest -n 2 --dist loadgroup
    --no-loadscope-reorder`` (the README's command): each module is a group (its module
    fixtures are made once), the modules that share a costly session fixture one group; the
    groups holding a ``slow`` test are handed out first, then those sharing a costly fixture,
    so that the longest work starts first rather than last on one worker."""
    modules: dict[str, list] = {}
    for item in items:
        if "shared_data" in item.fixturenames:
            item.add_marker(pytest.mark.data)
        if item.get_closest_marker("xdist_group") is not None:
            raise pytest.UsageError(f"{item.nodeid}: tests/conftest.py sets each test's xdist_group; set none")
        modules.setdefault(str(item.path), []).append(item)
    rank: dict[str, tuple[bool, bool]] = {}  # node id -> sort key (False first)
    for path, module_items in modules.items():
        fixtures = {name for item in module_items for name in item.fixturenames}
        group = next((name for name in COSTLY_SESSION_FIXTURES if name in fixtures), Path(path).stem)
        slow = any(item.get_closest_marker("slow") for item in module_items)
        for item in module_items:
            item.add_marker(pytest.mark.xdist_group(group))
            rank[item.nodeid] = (not slow, group not in COSTLY_SESSION_FIXTURES)
    items.sort(key=lambda item: rank[item.nodeid])  # stable: the order within a group is kept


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
