"""``slam-app`` command line. Thin: parses, builds the config, calls pipeline / loaders."""

from __future__ import annotations

import logging
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from slam_app.choices import (
    Alignment,
    DeltaUnit,
    ExportFormat,
    G2oInformation,
    Initialization,
    LidarBeams,
    OdometryKind,
    OptimizerMethod,
)
from slam_app.config import dump_config, list_presets, load_config
from slam_app.errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Lidar and multi-sensor SLAM.")
config_app = typer.Typer(no_args_is_help=True, help="Show configuration.")
app.add_typer(config_app, name="config")

err_console = Console(stderr=True)
log = logging.getLogger("slam_app")


def _setup_logging(verbose: bool) -> None:
    root = logging.getLogger("slam_app")
    root.setLevel(logging.DEBUG)
    if not any(isinstance(h, RichHandler) for h in root.handlers):
        handler = RichHandler(console=err_console, show_path=False, show_time=False)
        handler.setLevel(logging.DEBUG if verbose else logging.WARNING)
        root.addHandler(handler)


def _fail(error: InputError) -> None:
    err_console.print(Text(f"error: {error.one_line()}", style="bold red"), soft_wrap=True)
    raise typer.Exit(code=2)


class _RateColumn(ProgressColumn):
    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("   -- scans/s" if speed is None else f"{speed:6.1f} scans/s", style="cyan")


@app.command("map")
def map_command(
    data: Path = typer.Argument(..., help="KITTI sequence, folder of scans, EuRoC folder or rosbag"),
    out: Path = typer.Option(..., "--out", "-o", help="run directory to create"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config (see `config dump`)"),
    preset: Optional[str] = typer.Option(None, help=f"config preset: {', '.join(list_presets())}"),
    dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="loader name (see `datasets`)"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground truth file (KITTI or TUM)"),
    start: int = typer.Option(0, help="first scan index"),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", help="number of scans to map"),
    lidar_topic: Optional[str] = typer.Option(None, help="rosbag PointCloud2 topic"),
    imu_topic: Optional[str] = typer.Option(None, help="rosbag Imu topic"),
    lidar_odometry: Optional[OdometryKind] = typer.Option(
        None, "--lidar-odometry", help="kiss (KISS-ICP) | loam (edge/plane features) | hybrid | genz (GenZ-ICP); "
        "default: the sensor profile's choice"),
    overwrite: bool = typer.Option(False, help="replace an existing run directory"),
    resume: bool = typer.Option(False, "--resume", help="go on with the killed or interrupted lidar run in --out "
                                "from its last checkpoint (with its own config and scan range)"),
    view: bool = typer.Option(False, "--view", help="show the run live in the browser viewer"),
    host: str = typer.Option("127.0.0.1", help="viewer address (with --view)"),
    port: int = typer.Option(8080, help="viewer port (with --view)"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log details to the terminal"),
) -> None:
    """Map a recording into a run directory (trajectory, keyframes, map.ply, metrics.json)."""
    _setup_logging(verbose)
    if resume:
        given = [name for name, value in (("--config", config), ("--preset", preset), ("--dataset", dataset),
                                          ("--gt", gt), ("--max-frames", max_frames), ("--lidar-topic", lidar_topic),
                                          ("--imu-topic", imu_topic), ("--lidar-odometry", lidar_odometry),
                                          ("--start", start or None), ("--overwrite", overwrite or None))
                 if value is not None]
        if given:
            _fail(InputError(None, f"--resume goes on with the run's own config.yaml and scan range: drop "
                                   f"{', '.join(given)}"))
        _resume(data, out, view, host, port)
        return
    try:
        cfg = load_config(config, preset)
        overrides = {"name": dataset, "gt_path": str(gt) if gt else None, "lidar_topic": lidar_topic,
                     "imu_topic": imu_topic}
        cfg.dataset = cfg.dataset.model_copy(update={k: v for k, v in overrides.items() if v is not None})
        if lidar_odometry is not None:
            cfg.lidar = cfg.lidar.model_copy(update={"odometry": lidar_odometry})
    except InputError as error:
        _fail(error)
    _map(data, out, cfg, start, max_frames, overwrite, view, host, port)


def _resume(data: Path, out: Path, view: bool, host: str, port: int) -> None:
    """``map --resume``: take the unfinished run in ``out`` over and go on with it."""
    from slam_app.session import RunDirectory, read_invocation

    try:
        invocation = read_invocation(out)
        if Path(invocation["data"]) != data.resolve():
            raise InputError(data, f"the run in {out} maps {invocation['data']}, not this input")
        if invocation["pipeline"] != "lidar":
            raise InputError(out, f"a {invocation['pipeline']} run cannot be resumed (only lidar runs keep a "
                                  "checkpoint): map it again with --overwrite")
        cfg = load_config(out / "config.yaml")
        run = RunDirectory.reopen(out)
    except InputError as error:
        _fail(error)
    _map(data, out, cfg, invocation["start"], invocation["max_frames"], view=view, host=host, port=port,
         reopened=run)


def _map(data: Path, out: Path, cfg, start: int = 0, max_frames: Optional[int] = None, overwrite: bool = False,
         view: bool = False, host: str = "127.0.0.1", port: int = 8080, reopened=None) -> dict:
    """Open the recording, plan, create the run directory (or go on in ``reopened``, a run
    taken over for --resume) and map with progress; prints the summary."""
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.plan import create_run, plan_mapping, run_plan

    try:
        source = open_dataset(data, cfg.dataset)
        plan = plan_mapping(source, cfg, start, max_frames)
        if plan.profiled is not None and plan.profiled.profile is not None:
            err_console.print(plan.profiled.profile.describe(), highlight=False)
        live = None
        if view and plan.pipeline == "lidar":
            from slam_app.viewer.live import LiveViewer

            live = LiveViewer(host, port)  # before the run directory: a taken port leaves nothing behind
        run = reopened if reopened is not None else create_run(data, out, plan, start, max_frames, overwrite)
    except InputError as error:
        if reopened is not None:
            reopened.release()
        _fail(error)
    run.start_log()
    if live is not None:
        err_console.print(f"live viewer on http://{host}:{port}")
    columns = [TextColumn(f"[bold]{'mapping' if plan.pipeline == 'lidar' else plan.pipeline}"), BarColumn(),
               MofNCompleteColumn()] + ([_RateColumn()] if plan.pipeline == "lidar" else []) + [TimeElapsedColumn()]
    with _guarded(run, out), Progress(*columns, console=err_console, transient=False) as progress:
        task = progress.add_task(plan.unit, total=plan.frames)
        metrics = run_plan(plan, source, run, start, max_frames,
                           on_progress=lambda n: progress.update(task, completed=n), on_update=live,
                           resume=reopened is not None)
    if plan.pipeline == "lidar":
        _print_summary(out, metrics)
    elif plan.pipeline == "gps_ins":
        _print_gps_ins_summary(out, metrics)
    else:
        _print_visual_summary(out, metrics, plan.pipeline)
    if live is not None:
        live.stop()
        err_console.print(f"inspect the finished run with: slam-app view {out}")
    return metrics


class Terminated(KeyboardInterrupt):
    """SIGTERM, taken like Ctrl-C: the run stops and keeps what it has."""


def _terminate(signum, frame) -> None:
    raise Terminated()


@contextmanager
def _guarded(run, out: Path) -> Iterator[None]:
    """Bad input: one-line error, exit 2; Ctrl-C: exit 130, SIGTERM: exit 143; all keep the
    partial run (INCOMPLETE) and release its lock."""
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        yield
    except InputError as error:
        err_console.print(f"partial outputs kept in {out} (marked INCOMPLETE)")
        _fail(error)
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        err_console.print(f"{what}: partial outputs kept in {out} (marked INCOMPLETE)")
        raise typer.Exit(code=143 if isinstance(exc, Terminated) else 130) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        run.stop_log()
        run.release()


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    table = Table(title=title, show_header=False)
    for name, value in rows:
        table.add_row(name, value)
    Console().print(table)


def _ate_rows(metrics: dict) -> list[tuple[str, str]]:
    ate = metrics.get("evaluation", {}).get("ate")
    if ate is None:
        return []
    label = {"se3": "SE3", "sim3": "Sim3"}.get(ate["alignment"], ate["alignment"])
    return [(f"ATE rmse ({label})", f"{ate['rmse']:.4f} m")]


def _print_gps_ins_summary(out: Path, metrics: dict) -> None:
    summary, walk = metrics["gps_ins"], metrics.get("bias_walk")
    _print_table(f"run {out} (gps_ins)", [
        ("states", f"{summary['states']} (from fix {summary['first_fix']})"),
        ("fixes gated", str(summary["gated_fixes"])),
        *([("bias walk", f"x{walk['factor']:g} the data sheet's")] if walk else []),
        ("time", f"{summary['ms_per_state']:.2f} ms a state"), *_ate_rows(metrics)])


def _print_visual_summary(out: Path, metrics: dict, mode: str) -> None:
    _print_table(f"run {out} ({mode})", [
        ("camera frames", str(metrics["frames"]["camera_frames"])),
        ("tracks per frame", f"{metrics['tracks']['mean_per_frame']:.0f}"), *_ate_rows(metrics)])


def _print_summary(out: Path, metrics: dict) -> None:
    frames, rate = metrics["frames"], metrics.get("scans_per_s")
    rpe = metrics.get("evaluation", {}).get("rpe")
    _print_table(f"run {out}", [
        ("scans registered", f"{frames['registered']} (skipped {frames['skipped']})"),
        ("keyframes", str(frames["keyframes"])),
        ("throughput", f"{rate:.1f} scans/s" if rate else "-"),
        ("map points", str(metrics.get("map_points", "-"))), *_ate_rows(metrics),
        *([("RPE rmse (1 frame)", f"{rpe['translation_m']['rmse']:.4f} m")] if rpe else [])])


@app.command("localize")
def localize_command(
    map_run: Path = typer.Argument(..., help="a complete `slam-app map` run: the map to localise in"),
    data: Path = typer.Argument(..., help="the recording to localise (any lidar loader)"),
    out: Path = typer.Option(..., "--out", "-o", help="run directory to create"),
    initial_pose: Optional[str] = typer.Option(None, "--initial-pose", help="x,y,z,yaw (m, m, m, deg) of the first "
                                               "scan in the map's frame, taken when it registers; default: place "
                                               "recognition, the map's origin one more hypothesis"),
    search: bool = typer.Option(False, "--global", help="no guess: find the recording in the map by place "
                                "recognition, trying later scans until it is sure"),
    extend: bool = typer.Option(False, "--extend", help="map what lies outside the map (keyframes, map.ply)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML over the map run's config.yaml "
                                          "(e.g. a localize: section)"),
    dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="loader name (see `datasets`)"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground truth file (KITTI or TUM)"),
    start: int = typer.Option(0, help="first scan index"),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", help="number of scans to localise"),
    overwrite: bool = typer.Option(False, help="replace an existing run directory"),
    view: bool = typer.Option(False, "--view", help="show the localisation live in the browser viewer"),
    host: str = typer.Option("127.0.0.1", help="viewer address (with --view)"),
    port: int = typer.Option(8080, help="viewer port (with --view)"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log details to the terminal"),
) -> None:
    """Track a recording in a saved run's map (poses in the map's frame, a status per scan)."""
    from slam_app.datasets import open_dataset
    from slam_app.datasets.base import frame_range
    from slam_app.pipelines.localize import parse_initial_pose, read_map_run, run_localization
    from slam_app.session import RunDirectory

    _setup_logging(verbose)
    try:
        if search and initial_pose is not None:
            raise InputError(None, "--global searches the map without a guess: drop --initial-pose or --global")
        if max_frames is not None and max_frames <= 0:
            raise InputError(None, f"--max-frames must be positive, got {max_frames}")
        pose = parse_initial_pose(initial_pose) if initial_pose is not None else None
        map_run = read_map_run(map_run)
        cfg = load_config(config, base=map_run.path / "config.yaml")
        own = load_config(config)  # the map run's recording and localize settings are not this run's
        cfg.dataset, cfg.localize = own.dataset, own.localize
        overrides = {"name": dataset, "gt_path": str(gt) if gt else None}
        cfg.dataset = cfg.dataset.model_copy(update={k: v for k, v in overrides.items() if v is not None})
        source = open_dataset(data, cfg.dataset)
        if not source.has_lidar:
            raise InputError(data, source.no_lidar_reason())
        live = None
        if view:
            from slam_app.viewer.live import LiveLocalizationViewer

            live = LiveLocalizationViewer(host, port, map_run.prior)
        total = len(frame_range(source.lidar_count(), start, max_frames))
        inputs = [data, map_run.path] + ([cfg.dataset.gt_path] if cfg.dataset.gt_path else [])
        run = RunDirectory.create(out, overwrite=overwrite, inputs=inputs)
    except InputError as error:
        _fail(error)
    run.start_log()
    if live is not None:
        err_console.print(f"live viewer on http://{host}:{port}")
    columns = [TextColumn("[bold]localising"), BarColumn(), MofNCompleteColumn(), _RateColumn(), TimeElapsedColumn()]
    with _guarded(run, out), Progress(*columns, console=err_console, transient=False) as progress:
        task = progress.add_task("scans", total=total)
        metrics = run_localization(source, map_run, cfg, run, pose, search, extend, start, max_frames,
                                   on_scan=lambda n: progress.update(task, completed=n), on_step=live)
    _print_localization_summary(out, metrics)
    if live is not None:
        live.stop()


def _print_localization_summary(out: Path, metrics: dict) -> None:
    console = Console()
    table = Table(title=f"localisation {out} in {metrics['map_run']}", show_header=False)
    counts = metrics["localization"]["status_counts"]
    table.add_row("scans", " / ".join(f"{n} {status}" for status, n in counts.items()))
    first = metrics["localization"]["first_localised_scan"]
    table.add_row("first localised", "never: the recording was not found in the map" if first is None else
                  f"scan {first} ({metrics['localization']['scans_until_localised']} scans in)")
    rate = metrics.get("scans_per_s")
    table.add_row("throughput", f"{rate:.1f} scans/s" if rate else "-")
    evaluation = metrics.get("evaluation", {})
    if "ate" in evaluation:
        table.add_row("ATE rmse (SE3)", f"{evaluation['ate']['rmse']:.4f} m")
    console.print(table)


@app.command("merge")
def merge_command(
    run_a: Path = typer.Argument(..., help="the first session (a complete `slam-app map` run): its frame is kept"),
    run_b: Path = typer.Argument(..., help="the second session, put into the first's frame"),
    out: Path = typer.Option(..., "--out", "-o", help="run directory to create"),
    overwrite: bool = typer.Option(False, help="replace an existing run directory"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log details to the terminal"),
) -> None:
    """Join two mapping sessions into one map and pose graph (inter-session loops, GNC)."""
    from slam_app.pipelines.merge import read_sessions, run_merge
    from slam_app.session import RunDirectory

    _setup_logging(verbose)
    try:
        a, b = read_sessions(run_a, run_b)
        run = RunDirectory.create(out, overwrite=overwrite, inputs=[run_a, run_b])
    except InputError as error:
        _fail(error)
    run.start_log()
    with _guarded(run, out):
        err_console.print("merging: looking for session B's places in session A ...")
        metrics = run_merge(a, b, run)
    console = Console()
    table = Table(title=f"merged {run_a} + {run_b} -> {out}", show_header=False)
    table.add_row("keyframes", f"{metrics['frames']['keyframes_a']} + {metrics['frames']['keyframes_b']}")
    stats = metrics["inter_session"]
    table.add_row("inter-session edges", f"{stats['accepted']} passed ICP of {stats['verified']} tried, "
                                         f"{stats['kept_by_gnc']} kept by GNC")
    if "ate" in metrics.get("evaluation", {}):
        table.add_row("ATE rmse (SE3, vs A's reference)", f"{metrics['evaluation']['ate']['rmse']:.4f} m")
    console.print(table)


#: The demo maps the simulator's lidar and stereo camera; its IMU is left out: on this simulator the
#: lidar alone is near exact and the IMU factors cost ATE (0.0028 -> 0.0164 m over 30 s of the
#: drive, bench/one_graph.py), and IMU deskewing is slow on its 60,000-point scans.
DEMO_SETTINGS = {"graph.imu_factors": False, "lidar.imu_deskew": False}


def _sensors_used(metrics: dict) -> str:
    """One line: which of the recording's sensors the run used, and for what."""
    parts = [f"lidar ({metrics['odometry']['kind']} odometry, {metrics.get('loops', {}).get('accepted', 0)} loops)"]
    graph = metrics.get("graph", {})
    camera = metrics.get("camera")
    if camera is not None:
        edges = graph.get("edges", {}).get("camera", 0)
        if "unused" in camera:
            parts.append(f"stereo camera not used ({camera['unused']})")
        else:
            parts.append(f"stereo camera (VO over {camera['frames']} frames; {edges} camera edges "
                         f"({graph.get('camera', {}).get('edges')}), "
                         f"{metrics['odometry'].get('camera_gap_guesses', 0)} odometry starts after a frame gap)")
    if graph.get("imu_factors"):
        parts.append(f"IMU ({graph['imu_factors']} factors)")
    elif metrics["dataset"].get("imu_samples"):
        parts.append("IMU not used (graph.imu_factors off)")
    return "; ".join(parts)


@app.command("demo")
def demo_command(
    out: Path = typer.Option(Path("runs/demo"), "--out", "-o", help="run directory (replaced if it is a run)"),
    no_view: bool = typer.Option(False, "--no-view", help="do not start the browser viewer"),
    seed: int = typer.Option(0, help="simulator seed"),
    duration: float = typer.Option(95.0, help="simulated seconds (one lap is 80 s)"),
    beams: LidarBeams = typer.Option(LidarBeams.b64, help="lidar beams"),
    cache_dir: Optional[Path] = typer.Option(None, help="where simulated sequences are cached"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Simulate the built-in town loop (once, cached), map it, print ATE and loops."""
    from slam_app.sim.sensors import LidarModel
    from slam_app.sim.sequence import SimConfig, cached_sequence

    _setup_logging(verbose)
    sim_config = SimConfig(seed=seed, duration_s=duration, lidar=LidarModel(beams=int(beams.value)))
    with Progress(TextColumn("[bold]simulating"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=err_console) as progress:
        task = progress.add_task("scans", total=None)
        sequence = cached_sequence(sim_config, cache_dir,
                                   on_scan=lambda n, total: progress.update(task, completed=n, total=total))
    err_console.print(f"sequence: {sequence}")
    metrics = _map(sequence, out, load_config(settings=DEMO_SETTINGS), overwrite=True)
    Console().print(f"sensors: {_sensors_used(metrics)}")
    loops = metrics.get("loops", {})
    Console().print(f"loops: {loops.get('accepted', 0)} accepted of {loops.get('candidates', 0)} candidates; "
                    f"ATE {metrics['evaluation']['ate']['rmse']:.3f} m against the simulator's ground truth "
                    f"(odometry only: {metrics['evaluation_odometry']['ate']['rmse']:.3f} m)")
    if not no_view:
        _serve(out, "127.0.0.1", 8080, 1_000_000)


def _serve(run: Path, host: str, port: int, point_budget: int) -> None:
    """Serve the viewer for ``run`` until Ctrl-C."""
    import time

    if point_budget < 1:
        _fail(InputError(None, f"--point-budget must be at least 1, got {point_budget}"))

    from slam_app.viewer.app import RunViewer
    from slam_app.viewer.batch import BatchViewer

    try:
        if (run / "results.json").is_file() and not (run / "trajectory_tum.txt").is_file():
            viewer = BatchViewer(run, host, port, point_budget)
        else:
            viewer = RunViewer(run, host, port, point_budget)
    except InputError as error:
        _fail(error)
    err_console.print(f"viewer on http://{host}:{port} (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.stop()


@app.command("view")
def view_command(
    run: Path = typer.Argument(..., help="run directory, or a batch directory"),
    host: str = typer.Option("127.0.0.1", help="address to serve on (0.0.0.0 for all)"),
    port: int = typer.Option(8080, help="port"),
    point_budget: int = typer.Option(1_000_000, help="most map points sent to the browser"),
) -> None:
    """Serve the browser viewer for a run, or a batch directory's runs together (Ctrl-C to stop)."""
    _serve(run, host, port, point_budget)


@app.command("batch")
def batch_command(
    plan: Path = typer.Argument(..., help="batch plan (YAML: recordings, configurations, sweeps)"),
    out: Path = typer.Option(..., "--out", "-o", help="batch directory: one run directory per run, results"),
    address: Optional[str] = typer.Option(None, help="an existing Ray cluster (e.g. ray://host:10001 or auto); "
                                          "default: Ray started here"),
    workers: Optional[int] = typer.Option(None, help="runs at a time (default: the CPUs here / resources.num_cpus)"),
    resume: bool = typer.Option(False, "--resume", help="go on with the batch in --out: completed runs are kept, "
                                "killed or interrupted ones resume, the rest run"),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Map every (recording, configuration) of a plan as Ray tasks; results.csv / .json, report.html.
    Exit 0 when every run completed, 1 when some failed."""
    from rich.progress import TimeRemainingColumn

    from slam_app.batch.plan import parse_plan
    from slam_app.batch.runner import require_ray, run_batch

    _setup_logging(verbose)
    try:
        require_ray()
        if workers is not None and workers < 1:
            raise InputError(None, f"--workers must be at least 1, got {workers}")
        try:
            text = plan.read_text()
        except OSError as exc:
            raise InputError(plan, f"cannot read the plan: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise InputError(plan, "cannot read the plan: not a text file") from None
        parsed = parse_plan(text, plan)
    except InputError as error:
        _fail(error)
    previous = signal.signal(signal.SIGTERM, _terminate)
    columns = [TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn()]
    try:
        with Progress(*columns, console=err_console) as progress:
            task = progress.add_task("", total=len(parsed.runs))

            def show(state) -> None:
                progress.update(task, completed=state.done, description=f"running {state.running}, failed "
                                f"{state.failed}, kept {state.skipped}")

            rows = run_batch(parsed, text, out, address, workers, resume, on_progress=show)
    except InputError as error:
        _fail(error)
    except KeyboardInterrupt as exc:
        err_console.print(f"{'terminated' if isinstance(exc, Terminated) else 'interrupted'}: results so far in "
                          f"{out}; go on with: slam-app batch {plan} --out {out} --resume")
        raise typer.Exit(code=143 if isinstance(exc, Terminated) else 130) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    table = Table(title=f"batch {out}")
    for column in ("run", "status", "ATE m", "loops", "scans/s", "wall s"):
        table.add_column(column)
    for row in rows:
        table.add_row(row["name"], row["status"] if row["status"] == "complete" else f"{row['status']}: "
                      f"{row['error']}", "-" if row["ate_rmse_m"] is None else f"{row['ate_rmse_m']:.4f}",
                      str(row["loops_accepted"] if row["loops_accepted"] is not None else "-"),
                      "-" if not row["scans_per_s"] else f"{row['scans_per_s']:.1f}",
                      "-" if row["wall_time_s"] is None else f"{row['wall_time_s']:.1f}")
    Console().print(table)
    Console().print(f"results: {out / 'results.csv'}, {out / 'report.html'}; compare the trajectories with: "
                    f"slam-app view {out}")
    if any(row["status"] != "complete" for row in rows):
        raise typer.Exit(code=1)


@app.command("export")
def export_command(
    run: Path = typer.Argument(..., help="run directory"),
    fmt: ExportFormat = typer.Option(..., "--format", "-f", help="what to write"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="output file (default RUN/export_<format>.<ext>)"),
    odometry: bool = typer.Option(False, help="odometry-only poses instead of the optimised ones"),
    voxel: Optional[float] = typer.Option(None, help="map voxel size for ply / pcd / laz (m, > 0)"),
) -> None:
    """Export a run's pose graph, trajectory or map."""
    from slam_app.export import export_run

    try:
        path = export_run(run, fmt.value, out, odometry, voxel)
    except InputError as error:
        _fail(error)
    Console().print(f"wrote {path}")


@app.command("optimize")
def optimize_command(
    graph: Path = typer.Argument(..., help="g2o file (3D VERTEX_SE3:QUAT / EDGE_SE3:QUAT, or 2D SE2)"),
    out: Path = typer.Option(..., "--out", "-o", help="optimised g2o file"),
    method: OptimizerMethod = typer.Option(OptimizerMethod.lm, help="optimizer"),
    init: Initialization = typer.Option(
        Initialization.auto, "--init", help="starting guess: auto (chordal, and the file's too when it starts below "
        "where chordal ended), "
        "file, chordal, shonan (certified rotations)"),
    max_iterations: int = typer.Option(100, help="optimizer iterations"),
    information: G2oInformation = typer.Option(
        G2oInformation.full, help="full: each edge's information as written (refused unless positive definite); "
        "blocks: its translation and rotation blocks alone, as SE-Sync reads its benchmark graphs"),
) -> None:
    """Optimise a g2o pose graph (first pose anchored) and write the result."""
    from slam_app.graph.optimize import optimize_g2o

    try:
        result = optimize_g2o(graph, out, method.value, max_iterations, init.value, information.value)
    except InputError as error:
        _fail(error)
    table = Table(title=f"{graph.name} ({'3D' if result.is3d else '2D'})", show_header=False)
    table.add_row("poses / factors", f"{result.vertices} / {result.factors}")
    table.add_row("start", f"{result.initialization} guess, error {result.start_error:.6g} "
                           f"(the file's: {result.initial_error:.6g})")
    if result.note:
        table.add_row("note", result.note)
    if result.certificate is not None:
        verdict = "certified globally optimal" if result.certificate["certified"] else "NOT certified"
        table.add_row("rotations", f"{verdict} (min eigenvalue {result.certificate['min_eigenvalue']:.3g})")
    table.add_row("error", f"{result.initial_error:.6g} -> {result.final_error:.10g}")
    table.add_row("iterations", str(result.iterations))
    table.add_row("time", f"{result.seconds:.3f} s")
    Console().print(table)
    Console().print(f"wrote {out}")


@app.command("eval")
def eval_command(
    run: Path = typer.Argument(..., help="run directory"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="reference (TUM, or KITTI with the run's stamps); "
                                      "default RUN/groundtruth_tum.txt"),
    align: Alignment = typer.Option(Alignment.se3, help="se3 | sim3 (monocular) | none | origin"),
    n_align: Optional[int] = typer.Option(None, help="fit the alignment to the first N poses only"),
    max_diff: float = typer.Option(0.01, help="max stamp difference for association (s)"),
    delta: float = typer.Option(1.0, help="RPE step (> 0)"),
    delta_unit: DeltaUnit = typer.Option(DeltaUnit.frames, help="RPE step unit"),
    odometry: bool = typer.Option(False, help="evaluate the odometry-only trajectory"),
    plots: bool = typer.Option(True, help="write PNG plots"),
) -> None:
    """ATE / RPE / KITTI segment metric of a run: table, RUN/eval.json, PNG plots."""
    align, delta_unit = align.value, delta_unit.value
    from slam_app.evaluation import evaluate_with_ate
    from slam_app.jsonio import to_json
    from slam_app.plots import plot_error_over_distance, plot_top_view
    from slam_app.session import load_run, write_atomic
    from slam_app.trajectory import read_trajectory

    try:
        if not delta > 0:
            raise InputError(None, f"--delta must be positive, got {delta:g}")
        loaded = load_run(run)
        if loaded.status != "complete":
            err_console.print(f"note: the run is {loaded.status}: evaluating the {len(loaded.trajectory)} odometry "
                              "poses it wrote before it stopped")
        estimate = loaded.trajectory
        if odometry:
            estimate = read_trajectory(loaded.path / "trajectory_odometry_tum.txt")
        gt_path = gt or loaded.path / "groundtruth_tum.txt"
        if not gt_path.is_file():
            raise InputError(gt_path, "no ground truth: pass --gt FILE")
        reference = read_trajectory(gt_path, stamps=estimate.stamps)
        try:
            result, ate_result = evaluate_with_ate(estimate, reference, max_diff, align, n_align, delta, delta_unit)
        except ValueError as exc:
            raise InputError(gt_path, str(exc)) from None
    except InputError as error:
        _fail(error)
    result["reference"] = str(gt_path)
    result["estimate"] = "odometry" if odometry else "optimised"
    suffix = "_odometry" if odometry else ""
    write_atomic(loaded.path / f"eval{suffix}.json", to_json(result))
    if plots:
        est, ref, errors = ate_result.estimate_aligned, ate_result.reference_positions, ate_result.errors
        title = f"{loaded.path.name}: ATE rmse {result['ate']['rmse']:.3f} m ({align})"
        plot_top_view(loaded.path / f"eval{suffix}_top_view.png", est, ref, errors, title)
        plot_error_over_distance(loaded.path / f"eval{suffix}_error_over_distance.png", ref, errors, title)
    table = Table(title=f"{run} vs {gt_path.name}", show_header=False)
    a = result["ate"]
    table.add_row(f"ATE ({align})", f"rmse {a['rmse']:.4f}  mean {a['mean']:.4f}  max {a['max']:.4f} m  "
                                    f"({a['pairs']} poses)")
    r = result["rpe"]
    table.add_row(f"RPE ({delta:g} {delta_unit})", f"{r['translation_m']['rmse']:.4f} m  "
                                                 f"{r['rotation_deg']['rmse']:.4f} deg (rmse)")
    k = result["kitti"]
    table.add_row("KITTI segments", f"{k['translation_pct']:.3f} %  {k['rotation_deg_per_100m']:.4f} deg/100m "
                                    f"({k['segments']} segments)" if k["segments"] else k["note"])
    Console().print(table)


@app.command("datasets")
def datasets_command() -> None:
    """List the data set loaders and what each reads."""
    from slam_app.datasets import LOADERS, manifest

    table = Table("name", "reads")
    for name, cls in LOADERS.items():
        table.add_row(name, cls.description)
    console = Console()
    console.print(table)
    console.print("\n[bold]A recording manifest[/bold] (`slam-app map recording.yaml`; examples/kitti00_*.yaml):",
                  highlight=False)
    console.print(manifest.__doc__.split("\n", 2)[2].rstrip(), highlight=False, markup=False, soft_wrap=True)


@config_app.command("dump")
def config_dump(
    data: Optional[Path] = typer.Argument(None, help="a recording: apply its sensor profile, as `map` would"),
    preset: Optional[str] = typer.Option(None, help=f"start from a preset: {', '.join(list_presets())}"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML to merge on top"),
    dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="loader name (see `datasets`)"),
) -> None:
    """Print the full configuration (defaults, preset, file; with DATA, the settings its sensor
    profile gives) as YAML; the profile and what it set go to stderr."""
    try:
        cfg = load_config(config, preset)
        if data is not None:
            from slam_app.datasets import open_dataset
            from slam_app.pipelines.profile import profile_config

            if dataset is not None:
                cfg.dataset = cfg.dataset.model_copy(update={"name": dataset})
            profiled = profile_config(open_dataset(data, cfg.dataset), cfg)
            cfg = profiled.config
            if profiled.profile is not None:
                err_console.print(profiled.profile.describe(), highlight=False)
            for setting in profiled.derived:
                err_console.print(f"  {setting.key}: {setting.value}  ({setting.why})", highlight=False)
            for key in profiled.kept:
                err_console.print(f"  {key}: kept as the config sets it", highlight=False)
        sys.stdout.write(dump_config(cfg))
    except InputError as error:
        _fail(error)


#: Shared libraries open3d loads from the system, and the Debian package of each.
SYSTEM_LIBRARIES = {"libusb-1.0.so.0": "libusb-1.0-0", "libGL.so.1": "libgl1", "libEGL.so.1": "libegl1",
                    "libgomp.so.1": "libgomp1", "libX11.so.6": "libx11-6"}


def missing_library_hint(exc: ImportError) -> str | None:
    """One line for an import that failed on a missing system library, or None."""
    text = str(exc)
    if "cannot open shared object file" not in text:
        return None
    library = text.split(":")[0].strip()
    package = SYSTEM_LIBRARIES.get(library)
    install = f": apt-get install {package}" if package else " (install the system package that provides it)"
    return f"a system library is missing, {library}{install}"


def main() -> None:
    """The console script: a usage error (an unknown option or choice, a missing argument) is
    one line and exit 2, like every other bad input; Ctrl-C outside a run is exit 130; a missing
    system library (open3d's) names its Debian package."""
    try:
        code = app(standalone_mode=False)
    except typer.Abort:
        sys.exit(130)
    except ImportError as exc:
        hint = missing_library_hint(exc)
        if hint is None:
            raise
        err_console.print(Text(f"error: {hint}", style="bold red"), soft_wrap=True)
        sys.exit(2)
    except typer.TyperException as exc:  # typer's usage errors (exit code 2) and the rest of its kind
        message = " ".join(exc.format_message().replace("Value error, ", "").split())
        err_console.print(Text(f"error: {message}", style="bold red"), soft_wrap=True)
        sys.exit(exc.exit_code)
    sys.exit(code or 0)


if __name__ == "__main__":
    main()
