"""JSON text for records holding numpy arrays and scalars."""

from __future__ import annotations

import json

import numpy as np


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value)}")


def to_json(data: dict) -> str:
    return json.dumps(data, indent=2, default=_json_default) + "\n"
