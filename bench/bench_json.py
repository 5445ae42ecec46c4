"""Where a bench writes its JSON: ``OUT/<name>_<UTC stamp>.json``, one file per run."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path


def write_results(out_dir: Path, name: str, data: object) -> Path:
    """Write ``data`` as indented JSON to ``out_dir/<name>_<YYYYmmddTHHMMSS>.json`` (UTC); the path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"{name}_{datetime.now(timezone.utc):%Y%m%dT%H%M%S}.json"
    out.write_text(json.dumps(data, indent=2))
    return out
