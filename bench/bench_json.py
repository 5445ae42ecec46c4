"""Where a bench writes its JSON: ``OUT/<name>_<UTC stamp>.json``, one file per run."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path


def results_path(out_dir: Path, name: str) -> Path:
    """``out_dir/<name>_<YYYYmmddTHHMMSS>.json`` (UTC, now); the folder is made."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir / f"{name}_{datetime.now(timezone.utc):%Y%m%dT%H%M%S}.json"


def write_results(out_dir: Path, name: str, data: object, path: Path | None = None) -> Path:
    """Write ``data`` as indented JSON to ``path`` (else a new ``results_path``); the path. A
    bench with long rows writes the same path after each row, so a stopped run keeps its rows."""
    out = path or results_path(out_dir, name)
    out.write_text(json.dumps(data, indent=2))
    return out
