"""The reader fuzz test (tests/test_fuzz_readers.py) with a larger example budget: per format,
examples tried and the outcome. Prints a table, writes JSON.

    python bench/fuzz_readers.py [--examples 500] [--out bench/results]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from bench_json import write_results
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=500, help="hypothesis examples per format")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    table = Table(title=f"readers fuzzed ({args.examples} examples each, fixed seed)")
    for column in ("format", "outcome", "s"):
        table.add_column(column)
    rows = []
    env = {**os.environ, "SLAM_APP_FUZZ_EXAMPLES": str(args.examples)}
    from tests.test_fuzz_readers import KINDS

    for kind in KINDS:
        start = time.perf_counter()
        result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                                 str(REPO / "tests" / "test_fuzz_readers.py"), "-k", f"[{kind}]"],
                                capture_output=True, text=True, cwd=REPO, env=env)
        seconds = time.perf_counter() - start
        outcome = "pass" if result.returncode == 0 else "FAIL"
        detail = "" if result.returncode == 0 else result.stdout[-2000:]
        rows.append({"format": kind, "examples": args.examples, "outcome": outcome, "seconds": seconds,
                     "detail": detail})
        table.add_row(kind, outcome, f"{seconds:.1f}")
    Console().print(table)
    for row in rows:
        if row["detail"]:
            Console().print(f"[bold]{row['format']}[/bold]\n{row['detail']}")
    out = write_results(args.out, "fuzz_readers", rows)
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    main()
