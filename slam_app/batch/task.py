"""One run of a batch, as a Ray task runs it: an ordinary ``slam-app map`` into
``DIR/<run name>``, in the worker's process, returning its results row.

A run directory left killed or interrupted by an earlier attempt (a worker that died, a batch
stopped with Ctrl-C) goes on from its checkpoint, as ``map --resume`` would; a failed or foreign
one is replaced (only when it is a slam_app run)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from slam_app.batch.plan import BatchRun
from slam_app.batch.results import row_from_metrics
from slam_app.config import load_config
from slam_app.errors import InputError
from slam_app.session import RunDirectory, read_invocation, read_metrics, run_status

log = logging.getLogger(__name__)


def run_config(run: BatchRun, num_cpus: float):
    """The run's configuration: defaults, preset, config file, the plan's settings; KISS-ICP's
    threads matched to the CPUs the task reserves unless the plan sets them."""
    config = load_config(run.config_file, run.preset, run.settings)
    overrides = {"name": run.dataset, "gt_path": str(run.gt) if run.gt else None}
    config.dataset = config.dataset.model_copy(update={k: v for k, v in overrides.items() if v is not None})
    threads_key = "lidar.kiss.registration.max_num_threads"
    if threads_key not in run.settings:
        config.lidar.kiss.registration.max_num_threads = max(1, int(num_cpus))
    return config


def planned_config(run: BatchRun, num_cpus: float):
    """``run_config`` with what the recording's sensor profile sets (``plan_mapping``): the
    configuration the run maps with and writes to its config.yaml."""
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.plan import plan_mapping

    config = run_config(run, num_cpus)
    return plan_mapping(open_dataset(run.data, config.dataset), config, run.start, run.max_frames).config


def _stored(path: Path) -> tuple[dict, object] | None:
    """The invocation and configuration a run directory holds, or None when either is unreadable."""
    try:
        return read_invocation(path), load_config(path / "config.yaml")
    except InputError:
        return None


def matches_plan(run: BatchRun, path: Path, config) -> bool:
    """Whether the run directory at ``path`` maps what ``run`` asks: the same recording, scan
    range and configuration (a plan edited between two ``--resume`` makes it stale)."""
    stored = _stored(path)
    return stored is not None and _same(run, config, *stored)


def _same(run: BatchRun, config, invocation: dict, stored_config) -> bool:
    return (invocation["data"] == str(run.data) and invocation["start"] == run.start
            and invocation["max_frames"] == run.max_frames and stored_config == config)


def _resumable(run: BatchRun, path: Path, config) -> bool:
    """A killed or interrupted lidar run of this very plan entry, which goes on from its checkpoint."""
    stored = _stored(path) if (path / "INCOMPLETE").exists() else None
    if stored is None or not _same(run, config, *stored) or stored[0]["pipeline"] != "lidar":
        return False
    try:
        return run_status(path, read_metrics(path)) in ("killed", "interrupted")
    except InputError:
        return False


def map_one(run: BatchRun, out_dir: Path, num_cpus: float) -> dict:
    """Map ``run`` into ``out_dir / run.name``; its results row (status complete or failed with
    the one-line reason). A worker that dies mid-run raises nothing here: Ray retries it."""
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.plan import create_run, plan_mapping, run_plan

    path = out_dir / run.name
    started = time.perf_counter()
    directory = None
    try:
        config = run_config(run, num_cpus)
        dataset = open_dataset(run.data, config.dataset)
        plan = plan_mapping(dataset, config, run.start, run.max_frames)  # with the sensor profile's settings
        resume = _resumable(run, path, plan.config)
        if resume:
            directory = RunDirectory.reopen(path)
        else:
            directory = create_run(run.data, path, plan, run.start, run.max_frames, overwrite=True)
        directory.start_log()
        metrics = run_plan(plan, dataset, directory, run.start, run.max_frames, resume=resume)
        return row_from_metrics(run, metrics, path)
    except InputError as error:
        return row_from_metrics(run, {"status": "failed", "error": error.one_line(),
                                      "wall_time_s": time.perf_counter() - started}, path)
    finally:
        if directory is not None:
            directory.stop_log()
            directory.release()
