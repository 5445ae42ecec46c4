"""DIR/report.html of a batch: the results table (sortable in the browser), ATE against each
swept parameter, and every run's trajectory per recording (top view), readable without a server."""

from __future__ import annotations

import html
from importlib import resources
from pathlib import Path

from slam_app.errors import InputError
from slam_app.trajectory import read_tum

_SHOWN = [("name", "run"), ("recording", "recording"), ("configuration", "configuration"), ("status", "status"),
          ("attempts", "attempts"), ("ate_rmse_m", "ATE m"), ("rpe_rmse_m", "RPE m"),
          ("kitti_translation_pct", "KITTI t %"), ("loops_accepted", "loops"), ("scans", "scans"),
          ("scans_per_s", "scans/s"), ("peak_rss_mb", "peak RSS MB"), ("wall_time_s", "wall s"), ("error", "error")]


def _cell(value) -> str:
    if value is None:
        return '<td data-value=""></td>'
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"<td>{html.escape(str(value))}</td>"
    text = f"{value:.4f}" if isinstance(value, float) and abs(value) < 10 else (
        f"{value:.1f}" if isinstance(value, float) else str(value))
    return f'<td class="num" data-value="{value!r}">{text}</td>'


def _trajectory(row: dict):
    path = Path(row["run_dir"]) / "trajectory_tum.txt"
    if row["status"] != "complete" or not path.is_file():
        return None
    try:
        return read_tum(path)
    except InputError:
        return None


def _reference(rows: list[dict], recording: str, first: float, last: float):
    """The ground truth beside the first complete run of ``recording`` (lidar frame) over the
    stamps the runs mapped, or None."""
    for row in rows:
        path = Path(row["run_dir"]) / "groundtruth_tum.txt"
        if row["recording"] == recording and row["status"] == "complete" and path.is_file():
            try:
                reference = read_tum(path)
            except InputError:
                return None
            inside = (reference.stamps >= first) & (reference.stamps <= last)
            return reference.positions[inside]
    return None


def _finish(fig, ax, labels: tuple[str, str, str], path: Path) -> str:
    """Axis labels and title, grid, legend; the figure saved to ``path``; its file name."""
    import matplotlib.pyplot as plt

    xlabel, ylabel, title = labels
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _plots(out_dir: Path, rows: list[dict], swept_keys: list[str]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    done = [r for r in rows if r["status"] == "complete" and r["ate_rmse_m"] is not None]
    for key in swept_keys:
        groups: dict[tuple[str, str], list[tuple[float, float]]] = {}
        for row in done:
            value = row["swept"].get(key)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                groups.setdefault((row["recording"], row["configuration"]), []).append((value, row["ate_rmse_m"]))
        if not groups:
            continue
        fig, ax = plt.subplots(figsize=(7, 4))
        for (recording, configuration), points in sorted(groups.items()):
            points.sort()
            ax.plot(*zip(*points), marker="o", label=f"{recording} / {configuration}")
        names.append(_finish(fig, ax, (key, "ATE rmse (m)", f"ATE against {key}"),
                             out_dir / f"batch_ate_{key.replace('.', '_')}.png"))
    for recording in sorted({r["recording"] for r in rows}):
        tracks = [(r["name"], _trajectory(r)) for r in rows if r["recording"] == recording]
        tracks = [(n, t) for n, t in tracks if t is not None and len(t)]
        if not tracks:
            continue
        fig, ax = plt.subplots(figsize=(7, 6))
        first, last = min(t.stamps[0] for _, t in tracks), max(t.stamps[-1] for _, t in tracks)
        reference = _reference(rows, recording, first, last)
        if reference is not None and len(reference):
            ax.plot(reference[:, 0], reference[:, 1], "k--", linewidth=1.0, label="ground truth")
        for run_name, trajectory in tracks:
            ax.plot(trajectory.positions[:, 0], trajectory.positions[:, 1], linewidth=1.2, label=run_name)
        ax.set_aspect("equal", adjustable="datalim")
        names.append(_finish(fig, ax, ("x (m)", "y (m)", f"trajectories on {recording} (top view, world = first "
                                                         "scan)"), out_dir / f"batch_trajectories_{recording}.png"))
    return names


def write_report(out_dir: Path, rows: list[dict], swept_keys: list[str]) -> Path:
    columns = _SHOWN[:3] + [(f"swept:{k}", k) for k in swept_keys] + _SHOWN[3:]
    header = "".join(f"<th>{html.escape(label)}</th>" for _, label in columns)
    body = []
    for row in rows:
        cells = "".join(_cell(row["swept"].get(key[6:]) if key.startswith("swept:") else row.get(key))
                        for key, _ in columns)
        body.append(f'<tr class="{"" if row["status"] == "complete" else "failed"}">{cells}</tr>')
    complete = sum(r["status"] == "complete" for r in rows)
    images = "\n".join(f'<img src="{n}" alt="{n[:-4]}">' for n in _plots(out_dir, rows, swept_keys))
    page = (resources.files("slam_app").joinpath("web", "batch_report.html").read_text()
            .replace("{name}", html.escape(out_dir.name))
            .replace("{summary}", html.escape(f"{len(rows)} runs, {complete} complete, {len(rows) - complete} "
                                              "not (failed, interrupted or not run)"))
            .replace("{header}", header).replace("{rows}", "\n".join(body)).replace("{images}", images))
    path = out_dir / "report.html"
    path.write_text(page)
    return path



