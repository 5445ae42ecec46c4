"""HTML pieces of the viewer: the metrics panel and the static run report page."""

from __future__ import annotations

import html
from importlib import resources
from pathlib import Path


def _template(name: str) -> str:
    return resources.files("slam_app").joinpath("web", name).read_text()


def metric_rows(metrics: dict) -> list[tuple[str, str]]:
    """The figures a user looks at first, as (label, value) text."""
    rows = []
    frames = metrics.get("frames", {})
    rows.append(("status", str(metrics.get("status", "?"))))
    rows.append(("scans", f"{frames.get('registered', '?')} registered, {frames.get('skipped', 0)} skipped"))
    rows.append(("keyframes", str(frames.get("keyframes", "?"))))
    evaluation = metrics.get("evaluation", {})
    if "ate" in evaluation:
        rows.append(("ATE rmse (SE3)", f"{evaluation['ate']['rmse']:.4f} m"))
        rows.append(("RPE rmse (1 frame)", f"{evaluation['rpe']['translation_m']['rmse']:.4f} m"))
    odometry = metrics.get("evaluation_odometry", {})
    if "ate" in odometry:
        rows.append(("ATE odometry only", f"{odometry['ate']['rmse']:.4f} m"))
    loops = metrics.get("loops")
    if loops:
        rows.append(("loops", f"{loops['accepted']} accepted / {loops['rejected']} rejected of "
                              f"{loops['candidates']} candidates"))
    check = metrics.get("odometry", {}).get("self_check")
    if check:
        reasons = ", ".join(f"{n} {why}" for why, n in check["reasons"].items()) or "none"
        kept = ", ".join(f"{start} {n}" for start, n in check["kept"].items()) or "none"
        rows.append(("odometry self-check", f"{check['checked']} checked ({reasons}); kept: {kept}"))
    if metrics.get("scans_per_s"):
        rows.append(("throughput", f"{metrics['scans_per_s']:.1f} scans/s"))
    for stage, timing in metrics.get("stages", {}).items():
        rows.append((f"{stage} ms/scan", f"{timing['per_scan_ms']:.1f}"))
    return rows


def _table(rows: list[tuple[str, str]]) -> str:
    return "\n".join(f"<tr><td>{html.escape(k)}</td><td><b>{html.escape(v)}</b></td></tr>" for k, v in rows)


def metrics_panel_html(metrics: dict) -> str:
    return _template("metrics_panel.html").replace("{rows}", _table(metric_rows(metrics)))


def write_report(run_path: Path, metrics: dict) -> Path:
    """RUN/report.html: metrics and the evaluation plots, readable without a server."""
    images = "\n".join(f'<img src="{p.name}" alt="{p.stem}">' for p in sorted(run_path.glob("eval*.png")))
    status = str(metrics.get("status", "?"))
    page = (_template("report.html").replace("{name}", html.escape(run_path.name))
            .replace("{status}", html.escape(status))
            .replace("{status_class}", "" if status == "complete" else "incomplete")
            .replace("{rows}", _table(metric_rows(metrics))).replace("{images}", images))
    out = run_path / "report.html"
    out.write_text(page)
    return out
