"""Scale: memory and per-scan cost over long drives of the simulator's town (defaults).

    python bench/scale.py [--durations 95 400] [--out bench/results]

Each duration is simulated once (cached), then mapped by `slam-app map` in a fresh process
(`--runs-dir DIR` keeps the run directories). The JSON is written after each row (`complete`
false until the last), so a stopped run keeps the rows it finished.
Per run: scans/s end to end (scans over the wall time of the whole command, finish included),
the loop's scans/s (metrics.json), peak RSS and which phase set it (the run's own memory log:
streaming, final optimisation, map), the RSS growth per keyframe while streaming, the
registration's median ms, the keyframe stage's mean ms (pose graph and loops; most scans
make no keyframe) and the mean of their sum (the per-scan time) in each quarter of the scans
(scan_timing.csv), the checkpoints' ms per scan, ATE against the exact truth
and accepted loops. 1600 s and 3600 s are optional rows (`--durations 95 400 1600 3600`):
about 30 and 70 minutes of mapping here.
`--variants defaults glibc-malloc no-checkpoints ... [--repeats N]`: each duration mapped under
each of these configs, interleaved (glibc-malloc: glibc's own moving malloc thresholds instead of
the fixed ones, ``run.malloc_thresholds_mb: null``; no-checkpoints: ``run.checkpoint_interval_s:
null``); the registration's last / first quarter is the figure the allocator moves.

`--map-build`: the final map's build alone, in a fresh process each, on synthetic keyframes
the size of the 400 s run's (1,471 keyframes of 12,000 points drawn from one 900,000-point
town, float32-rounded as stored): the peak RSS it adds, built in one go (every scan moved and
stacked at once, as before 2026-12-24) and streamed (``mapping.build_map``'s chunks).
`--durations --map-build` (no durations) runs the map build alone.

`--memory-profile DURATION_S SCANS`: where the memory goes, in a fresh process: the core alone
over the first SCANS scans of that drive (keyframe scans stored and read back as in a run),
tracemalloc from keyframe 100 on (Python's allocations by file) beside the RSS growth, and each
subsystem's state as pickled bytes (what iSAM2 and the libraries hold in C++ is the rest).

`--isam-replay DURATION_S SCANS`: iSAM2's update cost alone, side by side: the core (defaults)
over the first SCANS scans of that drive records the pose graph's calls into iSAM2
(``PoseGraph.isam_calls``: the keyframes' factors and values, loops included), which are then
made again on a fresh solver under each setting (factorisation x relinearisation threshold;
QR at 0.01 was the default before 2026-12-24, Cholesky at 0.1 is now), timing every update:
the mean ms by quarter of the updates, and the updates a setting found indeterminate.

`--batch-compare DURATION_S SCANS`: the final batch alone, side by side: the core (defaults)
over the first SCANS scans of that drive, then ``LidarSlam.finish`` on a copy of its state under
each variant: QR throughout (the default with IMU factors before 2026-12-24) and Cholesky in GNC
and LM, then a QR LM from where Cholesky stopped (now); ``finish`` includes the IMU edges'
marginals. Reported: seconds, ATE against the exact truth, loops kept,
the graph's error, and how far apart the two put the keyframes.

`--imu-edges-compare DURATION_S SCANS`: the IMU factors as edges alone, side by side on the
core's state after SCANS scans and its final batch: each step's velocity / bias uncertainty from
the whole graph's joint marginals (the export's), from each variable's own marginal (tried),
given the poses along the chain (tried), and none; seconds, how far each way's edge information
lies from the joint marginals', and the edges' chi2 against the exact truth.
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
from bench_json import results_path, write_results
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]


def quarters(values: np.ndarray, statistic=np.median) -> list[float]:
    """``statistic`` (the median) of each quarter of ``values``, in order."""
    return [float(statistic(part)) for part in np.array_split(values, 4)]


VARIANTS = {  # name: the config the run is given beside the defaults
    "defaults": "",
    "glibc-malloc": "run: {malloc_thresholds_mb: null}\n",
    "no-checkpoints": "run: {checkpoint_interval_s: null}\n",
    "glibc-malloc-no-checkpoints": "run: {malloc_thresholds_mb: null, checkpoint_interval_s: null}\n",
}


def keyframe_stage_by_loop(run_dir: Path, timing: np.ndarray) -> tuple[list[float], list[float]]:
    """The keyframe stage's median ms by quarter of the keyframes, on the keyframes that closed a
    loop (search, ICP verification and the iSAM2 update with the loop) and on the others."""
    stamps = np.array([k["stamp"] for k in json.loads((run_dir / "keyframes" / "index.json").read_text())["keyframes"]])
    keyframe_ms = timing[np.isin(np.round(timing[:, 1], 6), np.round(stamps, 6)), 3]
    graph = json.loads((run_dir / "graph.json").read_text())
    closed = np.zeros(len(keyframe_ms), dtype=bool)
    closed[[e["to"] for e in graph["edges"] if e["kind"] == "loop" and e["accepted"]]] = True
    rows = []
    for chosen in (closed, ~closed):
        rows.append([float(np.median(part[mask])) if mask.any() else float("nan")
                     for part, mask in zip(np.array_split(keyframe_ms, 4), np.array_split(chosen, 4))])
    return rows[0], rows[1]


def run(duration: float, work: Path, variant: str = "defaults", repeat: int = 0) -> dict:
    from slam_app.sim.sequence import SimConfig, cached_sequence

    sequence = cached_sequence(SimConfig(duration_s=duration))
    name = f"map_{int(duration)}" + ("" if variant == "defaults" else f"_{variant}") + (f"_{repeat}" if repeat else "")
    out = work / name
    if out.exists():
        raise SystemExit(f"{out} exists: choose another --runs-dir")
    command = [sys.executable, "-m", "slam_app.cli", "map", str(sequence), "--out", str(out)]
    if VARIANTS[variant]:
        config = work / f"{name}.yaml"
        config.write_text(VARIANTS[variant])
        command += ["--config", str(config)]
    t0 = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if result.returncode != 0:
        raise RuntimeError(f"map {sequence}: {result.stderr[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    timing = np.loadtxt(out / "scan_timing.csv", delimiter=",", skiprows=1, ndmin=2)
    memory = metrics["memory"]
    peaks = memory["peak_rss_mb_after"]
    phase = next(name for name, peak in peaks.items() if peak >= metrics["peak_rss_mb"] - 0.5)
    scans = metrics["frames"]["registered"]
    register_quarters = quarters(timing[:, 2])
    loop_ms, other_ms = keyframe_stage_by_loop(out, timing)
    return {"duration_s": duration, "variant": variant, "allocator": metrics.get("allocator"), "scans": scans,
            "keyframes": metrics["frames"]["keyframes"],
            "scans_per_s_end_to_end": scans / wall, "scans_per_s_loop": metrics["scans_per_s"], "wall_s": wall,
            "peak_rss_mb": metrics["peak_rss_mb"], "peak_phase": phase, "peak_rss_mb_after": peaks,
            "first_keyframe_rss_mb": memory["first_keyframe_rss_mb"], "stream_end_rss_mb": memory["stream_end_rss_mb"],
            "rss_per_keyframe_mb": memory["rss_per_keyframe_mb"],
            "register_ms_quarters": register_quarters,
            "register_last_over_first": register_quarters[-1] / register_quarters[0],
            "keyframe_ms_quarters": quarters(timing[:, 3], np.mean),
            "per_scan_ms_quarters": quarters(timing[:, 2] + timing[:, 3], np.mean),
            "loop_keyframe_ms_quarters": loop_ms, "other_keyframe_ms_quarters": other_ms,
            "keyframe_scans": metrics.get("keyframe_scans"),
            "final_batch_steps_s": metrics.get("final_batch_steps_s"),
            "batch_steps": metrics.get("graph", {}).get("batch_steps"),
            "stages_ms_per_scan": {k: v["per_scan_ms"] for k, v in metrics["stages"].items()},
            "final_stage_s": sum(metrics["stages"].get(k, {}).get("total_ms", 0.0) for k in ("optimize", "imu_edges"))
            / 1e3,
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


def memory_profile_child(duration: float, scans: int, warm_keyframes: int = 100) -> None:
    """In this (fresh) process: the core over the first ``scans`` scans of the drive, keyframe
    scans stored in a temporary folder and read back as a map run does; from keyframe
    ``warm_keyframes`` on, tracemalloc (Python's allocations, by file) beside the RSS; at the end
    each subsystem's state as pickled bytes. Prints one JSON line."""
    import pickle
    import tracemalloc

    from slam_app.config import SlamConfig
    from slam_app.core.slam import LidarSlam
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.lidar import calibrated_imu_link, gps_link
    from slam_app.pipelines.memory import current_rss_mb
    from slam_app.pipelines.profile import profile_config
    from slam_app.sim.sequence import SimConfig, cached_sequence
    from slam_app.types import ImuBatch, LidarScan

    dataset = open_dataset(cached_sequence(SimConfig(duration_s=duration)))
    config = profile_config(dataset, SlamConfig(), 0).config
    link, _ = calibrated_imu_link(dataset, config)
    slam = LidarSlam(config, link, gps_link(dataset, config.gps_ins.gps_sigma_m))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        slam.read_keyframe_scans_back(lambda k: np.load(folder / f"{k:06d}.npy"))
        start = None
        for item in dataset.stream(0, scans):
            if isinstance(item, ImuBatch) and dataset.streams_imu:
                slam.add_imu(item)
            if not isinstance(item, LidarScan):
                continue
            step = slam.process(item)
            if step.first_keyframe_again is not None:
                np.save(folder / "000000.npy", step.first_keyframe_again.points.astype(np.float32))
            if step.keyframe is not None:
                np.save(folder / f"{step.keyframe.id:06d}.npy", step.keyframe.points.astype(np.float32))
                if step.keyframe.id == warm_keyframes:
                    tracemalloc.start()
                    start = (current_rss_mb(), step.keyframe.id)
        if start is None:
            raise SystemExit(f"fewer than {warm_keyframes} keyframes in {scans} scans")
        snapshot = tracemalloc.take_snapshot()
        traced_mb = tracemalloc.get_traced_memory()[0] / 2**20
        tracemalloc.stop()
    added = len(slam.keyframes) - 1 - start[1]
    by_file = [{"file": str(stat.traceback[0].filename).split("site-packages/")[-1].split("/work/main/")[-1],
                "mb": stat.size / 2**20} for stat in snapshot.statistics("filename")[:12]]
    backend = slam.backend
    parts = {"odometry": slam.odometry, "pose graph (no iSAM2)": backend.graph, "place database": backend.places,
             "scan poses and stamps": (slam.poses, slam.stamps)}
    pickled = {name: len(pickle.dumps(part, protocol=pickle.HIGHEST_PROTOCOL)) / 2**20 for name, part in parts.items()}
    print(json.dumps({"duration_s": duration, "scans": scans, "keyframes": len(slam.keyframes),
                      "from_keyframe": start[1], "rss_growth_mb": current_rss_mb() - start[0],
                      "keyframes_added": added, "traced_growth_mb": traced_mb, "traced_by_file_mb": by_file,
                      "pickled_mb": pickled, "keyframe_scans_in_ram": slam.scans.in_ram()}))


ISAM_SETTINGS = (("QR", 0.01), ("QR", 0.1), ("CHOLESKY", 0.01), ("CHOLESKY", 0.1))


def replay_isam(calls: tuple, factorization: str, threshold: float) -> dict:
    """Make the recorded iSAM2 calls again on a solver with this factorisation and threshold (a
    recorded fresh QR solver stays QR); each update's ms."""
    import gtsam

    def solver(qr: bool | None = None) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(threshold)
        params.setFactorization("QR" if qr else factorization)
        return gtsam.ISAM2(params)

    isam, ms, failed = solver(), [], 0
    for fresh_qr, factors, values in calls:
        if fresh_qr is not None:
            isam = solver(fresh_qr)
        t0 = time.perf_counter()
        try:
            isam.update(factors, values)
        except RuntimeError:
            failed += 1
        ms.append(1e3 * (time.perf_counter() - t0))
    return {"factorization": factorization, "relinearize_threshold": threshold,
            "update_ms_quarters": quarters(np.array(ms), np.mean), "total_s": sum(ms) / 1e3, "failed_updates": failed}


def isam_replay_child(duration: float, scans: int) -> None:
    """In this (fresh) process: record the core's iSAM2 calls over the first ``scans`` scans,
    replay them under each of ``ISAM_SETTINGS``; prints one JSON line."""
    _, slam = _core_over(duration, scans)
    calls = slam.backend.graph.isam_calls
    rows = [replay_isam(calls, factorization, threshold) for factorization, threshold in ISAM_SETTINGS]
    print(json.dumps({"duration_s": duration, "scans": scans, "keyframes": len(slam.keyframes),
                      "updates": len(calls), "loops": slam.backend.stats.accepted, "settings": rows}))


BATCH_VARIANTS = (("QR throughout (before 2026-12-24)", True),
                  ("Cholesky GNC and LM, then a QR LM from there (now)", False))


def batch_compare_child(duration: float, scans: int) -> None:
    """In this (fresh) process: the core (defaults) over the first ``scans`` scans, then its final
    batch (``LidarSlam.finish``) on a copy of that state under each of ``BATCH_VARIANTS``: time,
    ATE against the exact truth, loops kept, and how far the variants' keyframes lie apart;
    prints one JSON line."""
    import pickle

    from slam_app.evaluation import ate

    dataset, slam = _core_over(duration, scans)
    state = pickle.dumps(slam, protocol=pickle.HIGHEST_PROTOCOL)
    rows, keyframes = [], []
    for name, qr in BATCH_VARIANTS:
        copy = pickle.loads(state)
        copy.backend.graph.qr = qr
        t0 = time.perf_counter()
        result = copy.finish()
        seconds = time.perf_counter() - t0
        keyframes.append(np.stack([result.keyframe_poses[k][:3, 3] for k in sorted(result.keyframe_poses)]))
        rows.append({"variant": name, "qr": qr, "final_s": seconds, "ate_m": ate(result.trajectory,
                     dataset.ground_truth).stats.rmse, "loops_kept": sum(e.kind == "loop" for e in result.graph.edges),
                     "graph_error": result.graph.error(), "failures": result.graph.failures})
    apart = np.linalg.norm(keyframes[0] - keyframes[1], axis=1)
    print(json.dumps({"duration_s": duration, "scans": scans, "keyframes": len(slam.keyframes),
                      "keyframes_apart_m": {"median": float(np.median(apart)), "max": float(apart.max())},
                      "variants": rows}))


def block_tridiagonal_covariances(diagonal: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The diagonal blocks of the inverse of a symmetric positive-definite block-tridiagonal
    matrix (``diagonal[m]`` = H[m, m], ``upper[m]`` = H[m, m + 1]): eliminated from the first
    block on, then a smoother's pass back, each block a sum of positive semi-definite terms.
    Raises ``numpy.linalg.LinAlgError`` for a singular matrix."""
    schur_inverse = np.empty_like(diagonal)
    for m in range(len(diagonal)):
        schur = diagonal[m] - (upper[m - 1].T @ schur_inverse[m - 1] @ upper[m - 1] if m else 0.0)
        inverse = np.linalg.inv(0.5 * (schur + schur.T))
        schur_inverse[m] = 0.5 * (inverse + inverse.T)
    out = np.empty_like(diagonal)
    out[-1] = schur_inverse[-1]
    for m in range(len(diagonal) - 2, -1, -1):
        gain = schur_inverse[m] @ upper[m]
        out[m] = schur_inverse[m] + gain @ out[m + 1] @ gain.T
    return out


KEY_DIMS = {"x": 6, "v": 3, "b": 6}  # Pose3, velocity, ConstantBias


def velocity_bias_covariances_given_poses(factors, values, keyframes: list[int]) -> dict[int, np.ndarray]:
    """9x9 covariance of (V(k), B(k)) per keyframe k of an IMU chain (consecutive ``keyframes``)
    given the poses: every X held at its estimate, so only the factors on velocities and biases
    count, and they link neighbours in the chain (IMU steps, bias walks, priors). That makes the
    information over the chain's velocities and biases block-tridiagonal: linearised at
    ``values`` and inverted in one pass each way, O(keyframes), where the joint marginals of the
    whole graph eliminate every loop's span. Tried for the export on 2026-12-25 and not taken:
    without the poses' own uncertainty the edges are far too confident (``--imu-edges-compare``).
    Raises ValueError for a factor on velocities / biases outside that shape,
    ``numpy.linalg.LinAlgError`` where the poses leave them unconstrained."""
    import gtsam
    from gtsam.symbol_shorthand import B, V

    slot = {}
    for m, k in enumerate(keyframes):
        slot[V(k)] = (m, 0)
        slot[B(k)] = (m, 3)
    diagonal = np.zeros((len(keyframes), 9, 9))
    upper = np.zeros((max(len(keyframes) - 1, 0), 9, 9))
    for f in range(factors.size()):
        factor = factors.at(f)
        keys = list(factor.keys()) if factor is not None else []
        if not any(key in slot for key in keys):
            continue
        spans, start = [], 0
        for key in keys:
            kind = chr(gtsam.Symbol(key).chr())
            if key not in slot and kind != "x":
                raise ValueError(f"a factor on the IMU chain's velocities / biases also has "
                                 f"{gtsam.DefaultKeyFormatter(key)}")
            if key in slot:
                spans.append((*slot[key], start, KEY_DIMS[kind]))
            start += KEY_DIMS[kind]
        information = factor.linearize(values).information()
        for m_a, offset_a, start_a, dim_a in spans:
            for m_b, offset_b, start_b, dim_b in spans:
                block = information[start_a:start_a + dim_a, start_b:start_b + dim_b]
                if m_a == m_b:
                    diagonal[m_a, offset_a:offset_a + dim_a, offset_b:offset_b + dim_b] += block
                elif m_b == m_a + 1:
                    upper[m_a, offset_a:offset_a + dim_a, offset_b:offset_b + dim_b] += block
                elif m_a != m_b + 1:
                    raise ValueError("a factor links the velocities / biases of keyframes not next to each "
                                     "other in the IMU chain")
    covariances = block_tridiagonal_covariances(diagonal, upper) if keyframes else diagonal
    return {k: covariances[m] for m, k in enumerate(keyframes)}


def imu_edges_compare_child(duration: float, scans: int) -> None:
    """In this (fresh) process: the core (defaults) over the first ``scans`` scans and its final
    batch, then the IMU factors as edges four ways, timed: the velocity / bias uncertainty from
    the whole graph's joint marginals (the export's), from each variable's marginal (tried),
    given the poses (along the chain; tried), and none; how far each edge's information lies from
    the joint marginals' (relative Frobenius norm) and each way's chi2 against the truth. Prints
    one JSON line."""
    import gtsam
    from edge_consistency import edge_chi2
    from gtsam.symbol_shorthand import B, V
    from scipy.linalg import block_diag

    from slam_app.graph.factor_edges import imu_edges, velocity_bias_covariances
    from slam_app.graph.io import graph_json

    def velocity_bias_marginal_covariances(marginals, keyframes: list[int]) -> dict[int, np.ndarray]:
        """Each variable's own marginal, no cross term (the export's in c2a5300, undone: slower
        than the joint marginals on real graphs)."""
        return {k: block_diag(marginals.marginalCovariance(V(k)), marginals.marginalCovariance(B(k)))
                for k in keyframes}

    dataset, slam = _core_over(duration, scans)
    t0 = time.perf_counter()
    slam.finish()
    final_s = time.perf_counter() - t0
    chain = slam.backend.imu_chain
    values, factors = chain.graph.values(), chain.graph.full_graph()
    keyframes = [i for i, _, _ in chain.steps]
    t0 = time.perf_counter()
    in_chain = sorted(gtsam.Symbol(key).index() for key in values.keys() if gtsam.Symbol(key).chr() == ord("v"))
    given = imu_edges(chain.steps, values, velocity_bias_covariances_given_poses(factors, values, in_chain))
    given_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    joint = imu_edges(chain.steps, values, velocity_bias_covariances(gtsam.Marginals(factors, values), keyframes))
    joint_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    per_variable = imu_edges(chain.steps, values,
                             velocity_bias_marginal_covariances(gtsam.Marginals(factors, values), keyframes))
    per_variable_s = time.perf_counter() - t0
    none = imu_edges(chain.steps, values, {})

    def apart(edges: list) -> dict:
        rel = np.array([np.linalg.norm(e.information - j.information) / np.linalg.norm(j.information)
                        for e, j in zip(edges, joint)])
        return {"median": float(np.median(rel)), "p95": float(np.percentile(rel, 95)), "max": float(rel.max())}

    truth = dataset.ground_truth
    stamps = {k.id: k.stamp for k in slam.keyframes}
    poses = {k.id: k.T_world_lidar for k in slam.keyframes}

    def chi2(edges: list) -> dict:
        """The edges' chi2 at the true poses (6 on average if the information is right)."""
        out = edge_chi2(graph_json(poses, stamps, edges), truth.stamps, truth.poses, "imu")
        return {"mean": float(np.mean(out)), "median": float(np.median(out))}

    print(json.dumps({"duration_s": duration, "scans": scans, "keyframes": len(slam.keyframes),
                      "chi2_against_truth": {"joint": chi2(joint), "per_variable": chi2(per_variable),
                                             "given_poses": chi2(given), "none": chi2(none)},
                      "per_variable_s": per_variable_s, "per_variable_vs_joint": apart(per_variable),
                      "imu_edges": len(joint), "final_s": final_s, "joint_marginals_s": joint_s,
                      "given_poses_s": given_s, "given_poses_vs_joint": apart(given), "none_vs_joint": apart(none)}))


def _core_over(duration: float, scans: int):
    """The simulator's drive and the core (defaults) after its first ``scans`` scans."""
    from slam_app.config import SlamConfig
    from slam_app.core.slam import LidarSlam
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.lidar import calibrated_imu_link, gps_link
    from slam_app.pipelines.profile import profile_config
    from slam_app.sim.sequence import SimConfig, cached_sequence
    from slam_app.types import ImuBatch, LidarScan

    dataset = open_dataset(cached_sequence(SimConfig(duration_s=duration)))
    config = profile_config(dataset, SlamConfig(), 0).config
    link, _ = calibrated_imu_link(dataset, config)
    slam = LidarSlam(config, link, gps_link(dataset, config.gps_ins.gps_sigma_m))
    for item in dataset.stream(0, scans):
        if isinstance(item, ImuBatch) and dataset.streams_imu:
            slam.add_imu(item)
        if isinstance(item, LidarScan):
            slam.process(item)
    return dataset, slam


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
    parser.add_argument("--memory-profile", type=float, nargs=2, metavar=("DURATION_S", "SCANS"),
                        help="also where the memory goes: the core over the first SCANS scans of that drive")
    parser.add_argument("--memory-profile-child", type=float, nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--isam-replay", type=float, nargs=2, metavar=("DURATION_S", "SCANS"),
                        help="also iSAM2's update cost under each setting, over the calls the core made on that drive")
    parser.add_argument("--isam-replay-child", type=float, nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--batch-compare", type=float, nargs=2, metavar=("DURATION_S", "SCANS"),
                        help="also the final batch under each factorisation, on the core's state after that drive")
    parser.add_argument("--batch-compare-child", type=float, nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=["defaults"],
                        help="map each duration under each of these configs, side by side (glibc-malloc: glibc's "
                        "own moving malloc thresholds, run.malloc_thresholds_mb null; no-checkpoints: "
                        "run.checkpoint_interval_s null)")
    parser.add_argument("--repeats", type=int, default=1, help="each variant this many times, interleaved")
    parser.add_argument("--imu-edges-compare", type=float, nargs=2, metavar=("DURATION_S", "SCANS"),
                        help="the IMU factors as edges alone, side by side: joint marginals (the export's), "
                        "per-variable marginals, given the poses, none")
    parser.add_argument("--imu-edges-compare-child", type=float, nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--runs-dir", type=Path, help="keep each run's directory here (map_<s>; default: a "
                        "temporary folder, removed at the end)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if args.map_build_child is not None:
        map_build_child(args.map_build_child)
        return
    if args.memory_profile_child is not None:
        memory_profile_child(args.memory_profile_child[0], int(args.memory_profile_child[1]))
        return
    if args.isam_replay_child is not None:
        isam_replay_child(args.isam_replay_child[0], int(args.isam_replay_child[1]))
        return
    if args.batch_compare_child is not None:
        batch_compare_child(args.batch_compare_child[0], int(args.batch_compare_child[1]))
        return
    if args.imu_edges_compare_child is not None:
        imu_edges_compare_child(args.imu_edges_compare_child[0], int(args.imu_edges_compare_child[1]))
        return
    path = results_path(args.out, "scale")
    command = "bench/scale.py " + " ".join(sys.argv[1:])
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for duration in args.durations:  # each row written as it completes: a stopped run keeps them
            for repeat in range(args.repeats):
                for variant in args.variants:
                    rows.append(run(duration, args.runs_dir or Path(tmp), variant, repeat))
                    write_results(args.out, "scale", {"command": command, "rows": rows, "complete": False}, path)
    builds = map_build_rows() if args.map_build else []
    profile = None
    if args.memory_profile:
        result = subprocess.run([sys.executable, __file__, "--memory-profile-child",
                                 *map(str, args.memory_profile)], capture_output=True, text=True, check=True)
        profile = json.loads(result.stdout.splitlines()[-1])
    replay = None
    if args.isam_replay:
        result = subprocess.run([sys.executable, __file__, "--isam-replay-child", *map(str, args.isam_replay)],
                                capture_output=True, text=True, check=True)
        replay = json.loads(result.stdout.splitlines()[-1])
    batch = None
    if args.batch_compare:
        result = subprocess.run([sys.executable, __file__, "--batch-compare-child", *map(str, args.batch_compare)],
                                capture_output=True, text=True, check=True)
        batch = json.loads(result.stdout.splitlines()[-1])
    edges_compare = None
    if args.imu_edges_compare:
        result = subprocess.run([sys.executable, __file__, "--imu-edges-compare-child",
                                 *map(str, args.imu_edges_compare)], capture_output=True, text=True, check=True)
        edges_compare = json.loads(result.stdout.splitlines()[-1])
    table = Table(title="scale: the simulator's town, defaults unless the variant says (one run a row, this machine)")
    for column in ("s", "variant", "scans", "keyframes", "scans/s (end to end / loop)", "peak RSS MB (phase)",
                   "RSS MB / keyframe", "register ms by quarter (median; last / first)",
                   "keyframe ms by quarter (mean)",
                   "keyframe ms, loop / other keyframes (median, first -> last quarter)",
                   "register + keyframe ms by quarter (mean; last / first)", "checkpoint ms / scan",
                   "final stage s (batch + IMU edges)", "ATE m", "loops"):
        table.add_column(column)
    for r in rows:
        table.add_row(f"{r['duration_s']:.0f}", r["variant"], str(r["scans"]), str(r["keyframes"]),
                      f"{r['scans_per_s_end_to_end']:.1f} / {r['scans_per_s_loop']:.1f}",
                      f"{r['peak_rss_mb']:.0f} ({r['peak_phase']})", f"{r['rss_per_keyframe_mb']:.3f}",
                      " ".join(f"{v:.0f}" for v in r["register_ms_quarters"])
                      + f" ({r['register_last_over_first']:.2f}x)",
                      " ".join(f"{v:.1f}" for v in r["keyframe_ms_quarters"]),
                      f"{r['loop_keyframe_ms_quarters'][0]:.0f} -> {r['loop_keyframe_ms_quarters'][-1]:.0f} / "
                      f"{r['other_keyframe_ms_quarters'][0]:.1f} -> {r['other_keyframe_ms_quarters'][-1]:.1f}",
                      " ".join(f"{v:.0f}" for v in r["per_scan_ms_quarters"])
                      + f" ({r['per_scan_ms_quarters'][-1] / r['per_scan_ms_quarters'][0]:.2f}x)",
                      f"{r['stages_ms_per_scan'].get('checkpoint', 0.0):.1f}", f"{r['final_stage_s']:.1f}",
                      f"{r['ate_m']:.4f}", str(r["loops_accepted"]))
    Console(width=200).print(table)
    for r in rows:
        if r["final_batch_steps_s"]:
            Console(width=200).print(f"{r['duration_s']:.0f} s {r['variant']}: final batch steps " + ", ".join(
                f"{name} {seconds:.1f} s (peak after {r['peak_rss_mb_after'].get(name, float('nan')):.0f} MB)"
                for name, seconds in r["final_batch_steps_s"].items()) + "; " + ", ".join(
                f"{step.get('step', 'failed')} {step.get('iterations', '-')} iterations"
                for step in r["batch_steps"] or []))
    if builds:
        table = Table(title="the map build alone: synthetic keyframes the size of the 400 s run's")
        for column in ("mode", "scans held MB", "peak RSS added MB", "map points", "s"):
            table.add_column(column)
        for b in builds:
            table.add_row(b["mode"], f"{b['held_by_scans_mb']:.0f}", f"{b['added_peak_mb']:.0f}", str(b["map_points"]),
                          f"{b['build_s']:.1f}")
        Console(width=200).print(table)
    if profile is not None:
        per = profile["keyframes_added"]
        Console(width=200).print(
            f"memory, {profile['duration_s']:.0f} s drive, keyframes {profile['from_keyframe']}-"
            f"{profile['keyframes']}: RSS +{profile['rss_growth_mb']:.0f} MB "
            f"({profile['rss_growth_mb'] / per:.3f} MB per keyframe), Python's allocations "
            f"+{profile['traced_growth_mb']:.0f} MB; by file: "
            + ", ".join(f"{f['file']} {f['mb']:.1f}" for f in profile["traced_by_file_mb"][:6])
            + "; state pickled (MB): " + ", ".join(f"{k} {v:.1f}" for k, v in profile["pickled_mb"].items()))
    if replay is not None:
        table = Table(title=f"iSAM2's update alone: the calls of the core over {replay['scans']} scans of the "
                      f"{replay['duration_s']:.0f} s drive ({replay['keyframes']} keyframes, {replay['loops']} loops), "
                      "made again under each setting")
        for column in ("factorisation", "relinearise at", "update ms by quarter (mean; last / first)", "total s",
                       "updates failed"):
            table.add_column(column)
        for r in replay["settings"]:
            q = r["update_ms_quarters"]
            table.add_row(r["factorization"], f"{r['relinearize_threshold']:g}",
                          " ".join(f"{v:.1f}" for v in q) + f" ({q[-1] / q[0]:.1f}x)", f"{r['total_s']:.1f}",
                          str(r["failed_updates"]))
        Console(width=200).print(table)
    if batch is not None:
        apart = batch["keyframes_apart_m"]
        table = Table(title=f"the final batch alone: the core's state after {batch['scans']} scans of the "
                      f"{batch['duration_s']:.0f} s drive ({batch['keyframes']} keyframes), finished under each "
                      f"variant (keyframes apart: median {apart['median']:.4f} m, max {apart['max']:.4f} m)")
        for column in ("variant", "final s", "ATE m", "loops kept", "graph error", "failures"):
            table.add_column(column)
        for r in batch["variants"]:
            table.add_row(r["variant"], f"{r['final_s']:.1f}", f"{r['ate_m']:.4f}", str(r["loops_kept"]),
                          f"{r['graph_error']:.6g}", str(len(r["failures"])))
        Console(width=200).print(table)
    if edges_compare is not None:
        c = edges_compare
        table = Table(title=f"the IMU factors as edges alone: the core's state after {c['scans']} scans of the "
                      f"{c['duration_s']:.0f} s drive ({c['keyframes']} keyframes, {c['imu_edges']} IMU edges) "
                      f"after its finish (batch and IMU edges, {c['final_s']:.1f} s)")
        for column in ("velocity / bias uncertainty", "s", "information vs joint marginals' (median / p95 / max)",
                       "chi2 against the truth (mean / median; 6 if right)"):
            table.add_column(column)
        truth = c["chi2_against_truth"]
        table.add_row("joint marginals of the whole graph (the export's)", f"{c['joint_marginals_s']:.2f}", "-",
                      f"{truth['joint']['mean']:.2f} / {truth['joint']['median']:.2f}")
        for name, key, seconds, way in (("each variable's marginal, no V-B cross term (tried)", "per_variable_vs_joint",
                                         f"{c['per_variable_s']:.2f}", "per_variable"),
                                        ("given the poses, along the chain (tried)", "given_poses_vs_joint",
                                         f"{c['given_poses_s']:.2f}", "given_poses"),
                                        ("none (preintegration noise alone)", "none_vs_joint", "-", "none")):
            a = c[key]
            table.add_row(name, seconds, f"{a['median']:.2%} / {a['p95']:.2%} / {a['max']:.2%}",
                          f"{truth[way]['mean']:.2f} / {truth[way]['median']:.2f}")
        Console(width=200).print(table)
    write_results(args.out, "scale", {"command": command, "rows": rows, "map_build": builds,
                                      "memory_profile": profile, "isam_replay": replay, "batch_compare": batch,
                                      "imu_edges_compare": edges_compare, "complete": True}, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
