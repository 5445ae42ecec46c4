"""Camera front-end and camera-only mapping on the real image sets: KITTI 07 frame-to-frame
rotation error (KLT vs ORB) and monocular Sim3 ATE; KITTI 01 stereo VO with the disparity offset
estimated from the tracks vs none; EuRoC V1_01 monocular VIO. Prints a table, writes JSON.

    python bench/camera_frontend.py [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table
from vo_frontends import rotation_errors_deg, tracked

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.evaluation import ate
from slam_app.pipelines.visual import run_visual
from slam_app.session import RunDirectory
from slam_app.vio.mono_vo import mono_vo

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def rotation_errors(mode: str) -> dict:
    dataset, K, observations, ms_per_frame = tracked(mode)
    errors, _ = rotation_errors_deg(observations, K, dataset.ground_truth.poses)
    mono = ate(mono_vo(observations, dataset.stamps, K), dataset.ground_truth, "sim3", max_diff=0.01)
    return {"rotation_error_median_deg": float(np.nanmedian(errors)),
            "rotation_error_max_deg": float(np.nanmax(errors)), "mono_sim3_ate_m": mono.stats.rmse,
            "tracking_ms_per_frame": ms_per_frame}


def mapped(folder: str, workdir: Path, **camera) -> dict:
    config = load_config()
    config.camera = config.camera.model_copy(update=camera)
    metrics = run_visual(open_dataset(DATA / folder, config.dataset), config,
                         RunDirectory.create(workdir / f"{folder}_{len(list(workdir.iterdir()))}"))
    return {"pipeline": metrics["pipeline"], "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
            "stereo_disparity_offset_px": metrics.get("stereo_disparity_offset_px")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    results = {"kitti07 klt": rotation_errors("klt"), "kitti07 orb": rotation_errors("orb")}
    with tempfile.TemporaryDirectory() as tmp:
        results["kitti01 stereo, offset estimated"] = mapped("kitti01_stereo_51", Path(tmp))
        results["kitti01 stereo, offset 0"] = mapped("kitti01_stereo_51", Path(tmp), stereo_disparity_offset_px=0.0)
        results["euroc_v101_micro vio"] = mapped("euroc_v101_micro", Path(tmp))
    table = Table(title="camera front-end and camera-only mapping on real images")
    for column in ("case", "result"):
        table.add_column(column)
    for name, r in results.items():
        if "rotation_error_median_deg" in r:
            text = (f"rotation error median {r['rotation_error_median_deg']:.4f} deg, max "
                    f"{r['rotation_error_max_deg']:.3f}; mono Sim3 ATE {r['mono_sim3_ate_m']:.3f} m; "
                    f"{r['tracking_ms_per_frame']:.0f} ms/frame")
        else:
            offset = r["stereo_disparity_offset_px"]
            text = f"{r['pipeline']}: ATE {r['ate_rmse_m']:.4f} m" + (f" (offset {offset:+.2f} px)" if offset else "")
        table.add_row(name, text)
    console = Console()
    console.print(table)
    out = write_results(args.out, "camera_frontend", results)
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
