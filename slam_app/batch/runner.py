"""`slam-app batch`: every run of a plan as a Ray task (local Ray started in-process, or an
existing cluster by address), at most ``workers`` at a time, each reserving its CPUs and
memory. A worker that dies (killed, out of memory) is retried ``plan.retries`` times, then the
run is marked failed with the reason; the batch goes on. Results are written after every run.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from slam_app.batch.plan import BatchRun, Plan
from slam_app.batch.report import write_report
from slam_app.batch.results import row_from_metrics, write_results
from slam_app.errors import InputError
from slam_app.jsonio import to_json
from slam_app.session import read_metrics, run_status, write_atomic

log = logging.getLogger(__name__)

BATCH_JSON = "batch.json"
INSTALL_HINT = "slam-app batch needs Ray, an optional extra: pip install -e \".[distributed]\" (or pip install ray)"


@dataclass
class BatchProgress:
    total: int
    done: int = 0
    failed: int = 0
    running: int = 0
    skipped: int = 0


def require_ray():
    try:
        import ray
    except ImportError:
        raise InputError(None, INSTALL_HINT) from None
    return ray


def check_directory(out_dir: Path, resume: bool) -> None:
    """``out_dir`` may take a new batch, or (``resume``) holds one; never deletes."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "batch output path exists and is not a directory")
    holds_batch = (out_dir / BATCH_JSON).is_file()
    if resume and not holds_batch:
        raise InputError(out_dir, "not a batch directory (no batch.json): nothing to resume")
    if not resume and out_dir.is_dir() and any(out_dir.iterdir()):
        hint = "pass --resume to go on with this batch" if holds_batch else "it is not a batch"
        raise InputError(out_dir, f"output directory is not empty ({hint}, or pick another --out)")


def write_plan(out_dir: Path, plan: Plan, plan_text: str) -> None:
    """The plan as given and as expanded (batch.json) into the batch directory."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_atomic(out_dir / "plan.yaml", plan_text)
        runs = [{key: str(value) if isinstance(value, Path) else value for key, value in vars(run).items()}
                for run in plan.runs]
        write_atomic(out_dir / BATCH_JSON, to_json({"runs": runs,
                                                    "resources": plan.resources.model_dump(),
                                                    "retries": plan.retries}))
    except OSError as exc:
        raise InputError(out_dir, f"cannot write the batch directory: {exc.strerror or exc}") from None


def completed_row(run: BatchRun, out_dir: Path, num_cpus: float) -> dict | None:
    """The row of a run that already completed in ``out_dir`` with the plan's recording and
    configuration (``--resume`` keeps it), else None."""
    from slam_app.batch.task import matches_plan, planned_config

    path = out_dir / run.name
    try:
        metrics = read_metrics(path)
        config = planned_config(run, num_cpus)
    except InputError:
        return None
    if run_status(path, metrics) != "complete" or metrics.get("status") != "complete":
        return None
    return row_from_metrics(run, metrics, path) if matches_plan(run, path, config) else None


def _failure_reason(ray, exc: BaseException) -> str:
    if isinstance(exc, ray.exceptions.OutOfMemoryError):
        return "out of memory: the worker was killed (raise resources.memory_gb or lower the workers)"
    if isinstance(exc, ray.exceptions.WorkerCrashedError):
        return "the worker process died (killed or crashed) on every attempt"
    if isinstance(exc, ray.exceptions.TaskCancelledError):
        return "cancelled"
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause if exc.cause is not None else exc
        return f"{type(cause).__name__}: {cause}".splitlines()[0]
    return f"{type(exc).__name__}: {exc}".splitlines()[0]


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A ``host:port`` address must answer within ``timeout_s``: Ray itself retries an unreachable
    one without end. (``auto`` and ``ray://`` addresses Ray checks itself.)"""
    import socket

    if address == "auto" or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(None, f"--address {address!r}: expected host:port, auto or ray://host:port")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise InputError(None, f"cannot reach the Ray cluster at {address}: {exc.strerror or exc}") from None


def _check_feasible(ray, plan: Plan) -> None:
    """A run needing more CPUs or memory than the whole cluster has would wait for ever."""
    available = ray.cluster_resources()
    need_memory = plan.resources.memory_gb * 2**30
    if available.get("CPU", 0) < plan.resources.num_cpus or available.get("memory", 0) < need_memory:
        raise InputError(None, f"a run reserves {plan.resources.num_cpus:g} CPUs and {plan.resources.memory_gb:g} GiB "
                               f"(plan resources:), the Ray cluster has {available.get('CPU', 0):g} CPUs and "
                               f"{available.get('memory', 0) / 2**30:.1f} GiB: lower them")


def run_batch(plan: Plan, plan_text: str, out_dir: Path, address: str | None = None, workers: int | None = None,
              resume: bool = False, on_progress: Callable[[BatchProgress], None] | None = None) -> list[dict]:
    """Run the plan into ``out_dir``; returns the rows (also in results.json / .csv, report.html)."""
    from slam_app.batch.task import map_one, run_config

    ray = require_ray()
    out_dir = Path(out_dir).resolve()  # run_dir in the results: valid from anywhere, and for remote workers
    check_directory(out_dir, resume)
    cpus = plan.resources.num_cpus
    for run in plan.runs:  # a bad preset, config file or key: one line now, not a failure per run later
        run_config(run, cpus)
    if address is None:
        import math
        import os

        local_cpus = os.cpu_count() or 1
        if cpus > local_cpus:
            raise InputError(None, f"a run reserves {cpus:g} CPUs (plan resources:), this machine has {local_cpus}")
        limit = workers or max(1, int(local_cpus // cpus))
        options = {"num_cpus": math.ceil(limit * cpus), "object_store_memory": 256 * 2**20}
    else:
        limit = workers or len(plan.runs)
        _check_reachable(address)
        options = {"address": address}
    try:
        ray.init(include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"join the Ray cluster at {address}" if address else "start Ray here"
        raise InputError(None, f"cannot {where}: {exc}".splitlines()[0]) from None
    try:
        _check_feasible(ray, plan)
        write_plan(out_dir, plan, plan_text)  # after Ray is up: a failed start leaves no folder
    except InputError:
        ray.shutdown()
        raise
    rows: dict[str, dict] = {}
    pending: list[BatchRun] = []
    for run in plan.runs:
        row = completed_row(run, out_dir, cpus) if resume else None
        if row is not None:
            rows[run.name] = row
        else:
            pending.append(run)
    progress = BatchProgress(total=len(plan.runs), done=len(rows), skipped=len(rows))
    started = time.time()

    def save(status: str) -> list[dict]:
        ordered = [rows[r.name] for r in plan.runs if r.name in rows]
        summary = {"status": status, "started_unix": started, "wall_time_s": time.time() - started,
                   "runs_total": len(plan.runs), "runs_skipped_complete": progress.skipped}
        write_results(out_dir, ordered, plan.swept_keys, summary)
        return ordered

    # max_calls=1: a fresh worker process per run, so that its peak RSS is its own and nothing
    # (memory, threads) carries from one run into the next
    task = ray.remote(num_cpus=cpus, memory=int(plan.resources.memory_gb * 2**30), max_retries=plan.retries,
                      max_calls=1)(map_one)
    in_flight: dict = {}
    queue = list(pending)
    try:
        if on_progress is not None:
            on_progress(progress)
        while queue or in_flight:
            while queue and len(in_flight) < limit:
                run = queue.pop(0)
                in_flight[task.remote(run, out_dir, cpus)] = run
            progress.running = len(in_flight)
            if on_progress is not None:
                on_progress(progress)
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
            for ref in ready:
                run = in_flight.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:  # a worker lost on every attempt, or a bug inside the run
                    row = row_from_metrics(run, {"status": "failed", "error": _failure_reason(ray, exc)},
                                           out_dir / run.name)
                    lost = (ray.exceptions.WorkerCrashedError, ray.exceptions.OutOfMemoryError,
                            ray.exceptions.NodeDiedError)
                    row["attempts"] = plan.retries + 1 if isinstance(exc, lost) else 1
                rows[run.name] = row
                progress.done += 1
                progress.failed += int(row["status"] != "complete")
                if row["status"] != "complete":
                    log.warning("run %s failed: %s", run.name, row["error"])
                save("running")
        progress.running = 0
        if on_progress is not None:
            on_progress(progress)
        ordered = save("complete")
        write_report(out_dir, ordered, plan.swept_keys)
        return ordered
    except BaseException:  # Ctrl-C, SIGTERM: stop the workers, keep what finished
        for ref, run in in_flight.items():
            ray.cancel(ref, force=True)
            rows[run.name] = {**row_from_metrics(run, {"status": "interrupted"}, out_dir / run.name),
                              "attempts": 1}
        for run in plan.runs:
            rows.setdefault(run.name, {**row_from_metrics(run, {"status": "not run"}, out_dir / run.name),
                                       "attempts": 0})
        save("interrupted")
        raise
    finally:
        ray.shutdown()
