"""What live viewing costs mapping: `slam-app map` on the same scans without and with
`--view`, a headless chromium connected to the live viewer for the whole run.

    python bench/live_view.py [--data ../shared/data/kitti_hdl64_101] [--repeats 2] [--out bench/results]
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time
from pathlib import Path

from bench_json import write_results
from rich.console import Console

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _browser(url: str, stop: threading.Event, connected: threading.Event) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page()
        page.goto(url)
        page.get_by_text("status").first.wait_for(timeout=60_000)
        connected.set()
        while not stop.is_set():
            time.sleep(0.2)
        browser.close()


def one_run(data: Path, workdir: Path, name: str, view: bool, browser_only: bool = False,
            browser: bool = True) -> float:
    """``browser_only``: chromium renders a live viewer that mapping does not feed, which
    isolates what the browser itself costs on this (shared, 2-core) machine."""
    config = load_config()
    dataset = open_dataset(data, config.dataset)
    run = RunDirectory.create(workdir / name)
    live = stop = thread = None
    if view or browser_only:
        from slam_app.viewer.live import LiveViewer

        port = _free_port()
        live = LiveViewer("127.0.0.1", port)
        stop, connected = threading.Event(), threading.Event()
        thread = threading.Thread(target=_browser, args=(f"http://127.0.0.1:{port}", stop, connected), daemon=True)
        if browser:
            thread.start()
            connected.wait(90)
    metrics = run_mapping(dataset, config, run, on_update=live if view else None)
    if view or browser_only:
        stop.set()
        if browser:
            thread.join(30)
        live.stop()
    return metrics["scans_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "kitti_hdl64_101")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    rates = {"no view": [], "live view + chromium": [], "chromium only (viewer not fed)": [],
             "live view, no browser": []}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            rates["no view"].append(one_run(args.data, Path(tmp), f"plain{repeat}", False))
            rates["live view + chromium"].append(one_run(args.data, Path(tmp), f"view{repeat}", True))
            rates["chromium only (viewer not fed)"].append(
                one_run(args.data, Path(tmp), f"browser{repeat}", False, browser_only=True))
            rates["live view, no browser"].append(one_run(args.data, Path(tmp), f"server{repeat}", True, browser=False))
    best = {k: max(v) for k, v in rates.items()}
    ratio = best["live view + chromium"] / best["no view"]
    ratio_updates = best["live view + chromium"] / best["chromium only (viewer not fed)"]
    ratio_server = best["live view, no browser"] / best["no view"]
    console = Console()
    for name, rate in best.items():
        console.print(f"{name:22s} {rate:6.1f} scans/s (best of {args.repeats}: {rates[name]})")
    console.print(f"throughput ratio live / no view: {ratio:.3f}; live / chromium-only: {ratio_updates:.3f} "
                  "(what the updates themselves cost)")
    console.print(f"server side only (no browser on this machine): {ratio_server:.3f}")
    out = write_results(args.out, "live_view", {"data": str(args.data), "rates": rates, "ratio": ratio,
                               "ratio_vs_browser_only": ratio_updates, "ratio_server_only": ratio_server})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
