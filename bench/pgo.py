"""`slam-app optimize` against a direct gtsam run on the SE-Sync pose graphs, in one run:
gtsam's LM from the file's guess beside ours from each initial guess (file, chordal, Shonan with
its certificate, auto = the default): final error and time (guess + optimiser).

    python bench/pgo.py [--graphs tinyGrid3D smallGrid3D ...] [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import gtsam
from bench_json import write_results
from rich.console import Console
from rich.table import Table

from slam_app.graph.g2o_check import check_g2o
from slam_app.graph.optimize import PRIOR_SIGMA, optimize_g2o

REPO = Path(__file__).resolve().parents[1]
# SE-Sync's convention for its benchmark graphs: each edge's translation and rotation blocks alone
# (cubicle's information is not positive definite with its cross terms: 5021 of 16869 edges)
INFORMATION = "blocks"
DEFAULT = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D", "cubicle", "kitti_00"]


def direct_gtsam(path: Path, is3d: bool) -> tuple[float, float]:
    """gtsam alone: readG2o (of the pose lines as ``--information blocks`` reads them, the same
    graph as ours), prior on the first key, LM (100 iterations). Time excludes I/O."""
    with tempfile.TemporaryDirectory() as tmp:
        clean = Path(tmp) / path.name
        clean.write_text("\n".join(check_g2o(path, INFORMATION).pose_lines) + "\n")
        graph, initial = gtsam.readG2o(str(clean), is3d)
    first = min(initial.keys())
    if is3d:
        noise = gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)
        graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), noise))
    else:
        noise = gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)
        graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    start = time.perf_counter()
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return graph.error(result), time.perf_counter() - start


METHODS = ("file", "chordal", "shonan", "auto")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "pose_graphs")
    parser.add_argument("--graphs", nargs="*", default=DEFAULT)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    table = Table(title="pose-graph optimisation: error (time: initial guess + optimiser)")
    for column in ("graph", "poses", "gtsam LM from file", *(f"ours {m}" for m in METHODS), "rotations certified",
                   "auto vs certified", "auto vs file"):
        table.add_column(column)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.graphs:
            path = args.data / f"{name}.g2o"
            ref_error, ref_time = direct_gtsam(path, name != "kitti_00")
            row = {"graph": name, "gtsam_file_error": ref_error, "gtsam_file_s": ref_time}
            cells = {}
            for method in METHODS:
                if method == "shonan" and name == "kitti_00":
                    cells[method] = "2D: -"
                    continue
                result = optimize_g2o(path, Path(tmp) / "out.g2o", "lm", initialization=method,
                                      information=INFORMATION)
                row["poses"] = result.vertices
                row[method] = {"error": result.final_error, "s": result.seconds, "start": result.initialization,
                               "start_error": result.start_error, "note": result.note,
                               "certificate": result.certificate}
                cells[method] = f"{result.final_error:.10g} ({result.seconds:.2f} s)" + (
                    "" if result.initialization == method else f" [{result.initialization}]")
            certificate = row.get("shonan", {}).get("certificate") or {}
            certified = bool(certificate.get("certified"))
            auto, file_ = row["auto"]["error"], row["file"]["error"]
            row["auto_vs_certified"] = (auto - row["shonan"]["error"]) / row["shonan"]["error"] if certified else None
            row["auto_vs_file"] = (auto - file_) / file_
            rows.append(row)
            shonan_note = row.get("shonan", {}).get("note", "")
            verdict = "yes" if certified else ("no" if certificate else (shonan_note[:48] or "-"))
            table.add_row(name, str(row["poses"]), f"{ref_error:.10g} ({ref_time:.2f} s)",
                          *(cells[m] for m in METHODS),
                          verdict,
                          "-" if row["auto_vs_certified"] is None else f"{row['auto_vs_certified']:+.1e}",
                          f"{row['auto_vs_file']:+.1e}")
    Console().print(table)
    out = write_results(args.out, "pgo", rows)
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    main()
