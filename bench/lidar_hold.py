"""How well each recording's lidar holds its keyframe steps: the share of the recent median
that each step's worst-held direction of translation keeps (``metrics.json graph.lidar_hold``,
``core/keyframe_backend.py``), and the steps the run calls weak (below 0.5 of it) or degenerate
(below ``graph.weak_lidar_ratio``, 0.2). On recordings without a degenerate stretch nothing should
be either; on the simulator's tunnel the steps inside should be degenerate.

Rows: kitti_hdl64_101 (defaults), livox_avia_hku_loop (livox preset), the simulator's 95 s town
(lidar only) and its 170 m tunnel (``tunnel_drive()``, lidar + stereo).

    python bench/lidar_hold.py [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench_json import write_results
from one_graph import _NO_CAMERA, _NO_IMU, map_run
from rich.console import Console
from rich.table import Table

from slam_app.sim.sequence import SimConfig, cached_sequence, tunnel_drive

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def recordings() -> list[tuple[str, Path, str | None, dict]]:
    """(name, data, preset, settings) per row; the simulator's sequences are made on first use."""
    return [("kitti_hdl64_101", DATA / "kitti_hdl64_101", None, {}),
            ("livox_avia_hku_loop", DATA / "livox_avia_hku_loop", "livox", {}),
            ("simulator town, 95 s", cached_sequence(SimConfig()), None, {**_NO_IMU, **_NO_CAMERA}),
            ("simulator tunnel, 170 m", cached_sequence(tunnel_drive()[0]), None, _NO_IMU)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, data, preset, settings) in enumerate(recordings()):
            metrics = map_run(data, Path(tmp) / f"run{i}", settings, preset=preset)
            rows[name] = {"preset": preset, "settings": settings, "keyframes": metrics["graph"]["nodes"],
                          **metrics["graph"]["lidar_hold"],
                          "ate_rmse_m": (metrics.get("evaluation") or {}).get("ate", {}).get("rmse")}
    path = write_results(args.out, "lidar_hold", rows)
    table = Table(title="Keyframe steps' lidar hold against the recent median")
    for column in ("recording", "keyframes", "share min", "share p5", "share median", "weak", "degenerate",
                   "ATE m"):
        table.add_column(column)
    for name, r in rows.items():
        share = r["share_of_recent_median"]  # empty where no step was measured
        quantiles = (f"{share[q]:.3f}" if q in share else "" for q in ("min", "p5", "median"))
        table.add_row(name, str(r["keyframes"]), *quantiles, str(r["weak"]), str(r["degenerate"]),
                      "" if r["ate_rmse_m"] is None else f"{r['ate_rmse_m']:.4f}")
    Console(width=170).print(table)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
