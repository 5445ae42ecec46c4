"""Scale: memory and per-scan cost over long drives of the simulator's town (defaults).

    python bench/scale.py [--durations 95 400] [--out bench/results]

Each duration is simulated once (cached), then mapped by `slam-app map` in a fresh process.
Per run: scans/s end to end (scans over the wall time of the whole command, finish included),
the loop's scans/s (metrics.json), peak RSS and which phase set it (the run's own memory log:
streaming, final optimisation, map), the RSS growth per keyframe while streaming, the
registration's median ms and the keyframe stage's mean ms (pose graph and loops; most scans
make no keyframe) in each quarter of the scans (scan_timing.csv), ATE against the exact truth
and accepted loops. 1600 s and 3600 s are optional rows (`--durations 95 400 1600 3600`):
about 30 and 70 minutes of mapping here.

`--map-build`: the final map's build alone, in a fresh process each, on synthetic keyframes
the size of the 400 s run's (1,471 keyframes of 12,000 points drawn from one 900,000-point
town, float32-rounded as stored): the peak RSS it adds, built in one go (every scan moved and
stacked at once, as before 2026-12-24) and streamed (``mapping.build_map``'s chunks).
`--durations --map-build` (no durations) runs the map build alone.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]


def quarters(values: np.ndarray, statistic=np.median) -> list[float]:
    """``statistic`` (the median) of each quarter of ``values``, in order."""
    return [float(statistic(part)) for part in np.array_split(values, 4)]


def run(duration: float, work: Path) -> dict:
    from slam_app.sim.sequence import SimConfig, cached_sequence

    sequence = cached_sequence(SimConfig(duration_s=duration))
    out = work / f"map_{int(duration)}"
    t0 = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "slam_app.cli", "map", str(sequence), "--out", str(out)],
                            capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if result.returncode != 0:
        raise RuntimeError(f"map {sequence}: {result.stderr[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    timing = np.loadtxt(out / "scan_timing.csv", delimiter=",", skiprows=1, ndmin=2)
    memory = metrics["memory"]
    peaks = memory["peak_rss_mb_after"]
    phase = next(name for name, peak in peaks.items() if peak >= metrics["peak_rss_mb"] - 0.5)
    scans = metrics["frames"]["registered"]
    return {"duration_s": duration, "scans": scans, "keyframes": metrics["frames"]["keyframes"],
            "scans_per_s_end_to_end": scans / wall, "scans_per_s_loop": metrics["scans_per_s"], "wall_s": wall,
            "peak_rss_mb": metrics["peak_rss_mb"], "peak_phase": phase, "peak_rss_mb_after": peaks,
            "first_keyframe_rss_mb": memory["first_keyframe_rss_mb"], "stream_end_rss_mb": memory["stream_end_rss_mb"],
            "rss_per_keyframe_mb": memory["rss_per_keyframe_mb"],
            "register_ms_quarters": quarters(timing[:, 2]), "keyframe_ms_quarters": quarters(timing[:, 3], np.mean),
            "stages_ms_per_scan": {k: v["per_scan_ms"] for k, v in metrics["stages"].items()},
            "ate_m": metrics["evaluation"]["ate"]["rmse"], "loops_accepted": metrics["loops"]["accepted"],
            "map_points": metrics["map_points"]}


def map_build_child(chunk_points: int) -> None:
    """In this (fresh) process: build the synthetic map, print what it added to the peak RSS."""
    from slam_app.mapping import build_map
    from slam_app.pipelines.memory import current_rss_mb, peak_rss_mb

    rng = np.random.default_rng(0)
    town = rng.uniform([0.0, 0.0, 0.0], [600.0, 200.0, 3.0], (900_000, 3))
    scans = [(town[rng.integers(0, len(town), 12_000)] + rng.normal(0.0, 0.01, (12_000, 3)))
             .astype(np.float32).astype(np.float64) for _ in range(1471)]
    before = current_rss_mb()
    t0 = time.perf_counter()
    world_map = build_map([np.eye(4)] * len(scans), scans, 0.2, chunk_points=chunk_points)
    print(json.dumps({"held_by_scans_mb": sum(s.nbytes for s in scans) / 2**20, "rss_before_mb": before,
                      "added_peak_mb": peak_rss_mb() - before, "map_points": len(world_map),
                      "build_s": time.perf_counter() - t0}))


def map_build_rows() -> list[dict]:
    rows = []
    from slam_app.mapping import MAP_CHUNK_POINTS

    for mode, chunk in (("one go", 10**12), ("streamed (default chunk)", MAP_CHUNK_POINTS)):
        result = subprocess.run([sys.executable, __file__, "--map-build-child", str(chunk)], capture_output=True,
                                text=True, check=True)
        rows.append({"mode": mode, "chunk_points": chunk, **json.loads(result.stdout.splitlines()[-1])})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", type=float, nargs="*", default=[95.0, 400.0])
    parser.add_argument("--map-build", action="store_true", help="also the map build alone, one go vs streamed")
    parser.add_argument("--map-build-child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    if args.map_build_child is not None:
        map_build_child(args.map_build_child)
        return
    with tempfile.TemporaryDirectory() as tmp:
        rows = [run(duration, Path(tmp)) for duration in args.durations]
    builds = map_build_rows() if args.map_build else []
    table = Table(title="scale: the simulator's town, defaults (one run each, this machine)")
    for column in ("s", "scans", "keyframes", "scans/s (end to end / loop)", "peak RSS MB (phase)",
                   "RSS MB / keyframe", "register ms by quarter (median)", "keyframe ms by quarter (mean)",
                   "ATE m", "loops"):
        table.add_column(column)
    for r in rows:
        table.add_row(f"{r['duration_s']:.0f}", str(r["scans"]), str(r["keyframes"]),
                      f"{r['scans_per_s_end_to_end']:.1f} / {r['scans_per_s_loop']:.1f}",
                      f"{r['peak_rss_mb']:.0f} ({r['peak_phase']})", f"{r['rss_per_keyframe_mb']:.3f}",
                      " ".join(f"{v:.0f}" for v in r["register_ms_quarters"]),
                      " ".join(f"{v:.1f}" for v in r["keyframe_ms_quarters"]),
                      f"{r['ate_m']:.4f}", str(r["loops_accepted"]))
    Console(width=200).print(table)
    if builds:
        table = Table(title="the map build alone: synthetic keyframes the size of the 400 s run's")
        for column in ("mode", "scans held MB", "peak RSS added MB", "map points", "s"):
            table.add_column(column)
        for b in builds:
            table.add_row(b["mode"], f"{b['held_by_scans_mb']:.0f}", f"{b['added_peak_mb']:.0f}", str(b["map_points"]),
                          f"{b['build_s']:.1f}")
        Console(width=200).print(table)
    path = write_results(args.out, "scale", {"command": "bench/scale.py " + " ".join(sys.argv[1:]), "rows": rows,
                                             "map_build": builds})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
