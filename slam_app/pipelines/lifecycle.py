"""One run lifecycle for every pipeline (lidar, camera): the configuration written first, the
``INCOMPLETE`` marker kept until every output exists, and on any exception (bad input, Ctrl-C,
a bug) the partial outputs and a metrics.json with ``status`` failed / interrupted written
before the exception goes on."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Protocol

from slam_app import __version__
from slam_app.config import SlamConfig, dump_config
from slam_app.errors import InputError
from slam_app.session import RunDirectory

log = logging.getLogger(__name__)


class RunJob(Protocol):
    """What a pipeline gives the lifecycle."""

    def execute(self) -> dict:
        """Do the whole job and write its outputs; returns metrics.json's content (status complete)."""
        ...

    def write_partial(self) -> None:
        """Write what has been computed so far (after a failure or an interrupt)."""
        ...

    def metrics(self, status: str, error: str | None = None) -> dict:
        """metrics.json's content now, with ``status`` and the error's one line."""
        ...


def run_lifecycle(make_job: Callable[[], RunJob], config: SlamConfig, run: RunDirectory,
                  resuming: bool = False) -> dict:
    """Write the config, build the job (``make_job``) and run it inside ``run``; returns its
    metrics. Exceptions propagate after the partial outputs and the failed / interrupted status
    have been written; the marker stays then. ``resuming``: the run goes on from its checkpoint;
    when the job cannot be built from it, the run is left as it was (still resumable once the
    cause is fixed), and its config is rewritten only after the checkpoint matched it."""
    if not resuming:
        run.write_config(dump_config(config))
    job: RunJob | None = None
    try:
        job = make_job()
        if resuming:
            run.write_config(dump_config(config))
        metrics = job.execute()
        run.write_metrics(metrics)
        run.mark_complete()
        return metrics
    except BaseException as exc:
        if job is None and resuming:
            raise
        status = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        message = exc.one_line() if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
        try:
            if job is None:
                run.write_metrics({"status": status, "slam_app_version": __version__, "error": message})
            else:
                job.write_partial()
                run.write_metrics(job.metrics(status, message))
        except Exception:  # never mask the original error
            log.exception("could not write partial outputs")
        raise
    finally:
        run.release()
