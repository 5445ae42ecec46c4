"""A batch's results table: one row per run (recording, configuration, swept values, status,
accuracy, loops, speed, memory), written as ``results.json`` and ``results.csv``."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from slam_app.batch.plan import BatchRun
from slam_app.errors import InputError
from slam_app.jsonio import to_json
from slam_app.session import write_atomic

RESULTS_JSON = "results.json"
RESULTS_CSV = "results.csv"
COLUMNS = ["name", "recording", "configuration", "status", "attempts", "error", "ate_rmse_m", "rpe_rmse_m",
           "kitti_translation_pct", "kitti_rotation_deg_per_100m", "loops_accepted", "scans", "scans_per_s",
           "peak_rss_mb", "wall_time_s", "run_dir"]


def row_from_metrics(run: BatchRun, metrics: dict, path: Path) -> dict:
    """The results row of ``run`` from its metrics.json content (or a failure's status and error)."""
    evaluation = metrics.get("evaluation", {})
    kitti = evaluation.get("kitti", {})
    return {
        "name": run.name, "recording": run.recording, "configuration": run.configuration,
        "swept": dict(run.swept), "status": metrics.get("status", "failed"),
        "attempts": 1 + len(metrics.get("resumed", [])), "error": metrics.get("error"),
        "ate_rmse_m": evaluation.get("ate", {}).get("rmse"),
        "rpe_rmse_m": evaluation.get("rpe", {}).get("translation_m", {}).get("rmse"),
        "kitti_translation_pct": kitti.get("translation_pct"),
        "kitti_rotation_deg_per_100m": kitti.get("rotation_deg_per_100m"),
        "loops_accepted": metrics.get("loops", {}).get("accepted"),
        "scans": metrics.get("frames", {}).get("registered"), "scans_per_s": metrics.get("scans_per_s"),
        "peak_rss_mb": metrics.get("peak_rss_mb"), "wall_time_s": metrics.get("wall_time_s"),
        "run_dir": str(path),
    }


def write_results(out_dir: Path, rows: list[dict], swept_keys: list[str], summary: dict) -> None:
    """results.json (``summary`` and the rows) and results.csv (one column per swept key)."""
    write_atomic(out_dir / RESULTS_JSON, to_json({**summary, "swept_keys": swept_keys, "runs": rows}))
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(COLUMNS[:3] + swept_keys + COLUMNS[3:])
    for row in rows:
        values = [row.get(c) for c in COLUMNS]
        writer.writerow(values[:3] + [row["swept"].get(k) for k in swept_keys] + values[3:])
    write_atomic(out_dir / RESULTS_CSV, text.getvalue())


def read_results(out_dir: Path) -> dict:
    path = Path(out_dir) / RESULTS_JSON
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "not a batch directory (no results.json)") from None
    except (OSError, ValueError) as exc:
        raise InputError(path, f"unreadable: {exc}".splitlines()[0]) from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        raise InputError(path, "not a slam_app batch results file (no runs list)")
    for index, row in enumerate(data["runs"]):
        if not isinstance(row, dict) or not all(isinstance(row.get(k), str) for k in ("name", "recording", "status")):
            raise InputError(path, f"run {index + 1} is not a results row (needs name, recording and status)")
    return data
