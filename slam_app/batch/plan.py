"""A batch plan: recordings x configurations (presets, config files, fixed settings and sweeps),
expanded into one ``BatchRun`` per run directory. Pure: reads no files but the plan text given.

A plan (YAML)::

    recordings:                      # paths relative to the plan file
      - {name: kitti, path: ../shared/data/kitti_hdl64_101}
      - {name: livox, path: ../shared/data/livox_avia_hku_loop, gt: .../optimized_poses.txt}
    configurations:
      - {name: default}
      - name: voxel
        preset: kitti                # and / or config: some.yaml
        set: {graph.enabled: false}  # dotted keys, for every run of this configuration
        sweep: {lidar.kiss.mapping.voxel_size: [0.5, 1.0, 1.5]}
        combine: cross               # cross (every combination) | zip (the i-th values together)
        recordings: [kitti]          # default: every recording
    name: "{recording}-{configuration}"   # + "-key=value" per swept key
    resources: {num_cpus: 1, memory_gb: 4}
    retries: 2                       # for a worker that dies (kill, out of memory)
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from slam_app.errors import InputError

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_RUN_NAME = re.compile(r"^[A-Za-z0-9_.=-]+$")  # a name and its "-key=value" parts


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Recording(_Strict):
    name: str = Field(description="how runs of this recording are named")
    path: str = Field(description="recording (KITTI sequence, scan folder, bag, ...), relative to the plan file")
    dataset: str | None = Field(None, description="loader name (see `slam-app datasets`); None: guessed")
    gt: str | None = Field(None, description="ground-truth file (KITTI or TUM), relative to the plan file")
    start: int = Field(0, ge=0, strict=True, description="first scan index")
    max_frames: int | None = Field(None, gt=0, strict=True, description="number of scans to map; None: all")

    @field_validator("name")
    @classmethod
    def _plain_name(cls, value: str) -> str:
        if not _NAME.match(value):
            raise ValueError(f"{value!r}: use letters, digits, '_', '.', '-' (it names folders)")
        return value


class Configuration(_Strict):
    name: str = Field(description="how runs of this configuration are named")
    preset: str | None = Field(None, description="config preset (see `slam-app config presets`)")
    config: str | None = Field(None, description="YAML config file, relative to the plan file")
    set: dict[str, Any] = Field(default_factory=dict, description="dotted config keys set for every run")
    sweep: dict[str, list[Any]] = Field(default_factory=dict, description="dotted config keys and their values")
    combine: str = Field("cross", pattern="^(cross|zip)$", description="cross: every combination of the swept "
                         "values; zip: the i-th value of every key together (lists of one length)")
    recordings: list[str] | None = Field(None, description="recording names this configuration runs on; None: all")

    @field_validator("name")
    @classmethod
    def _plain_name(cls, value: str) -> str:
        return Recording._plain_name(value)

    @model_validator(mode="after")
    def _sweep_shape(self) -> Configuration:
        if any(len(values) == 0 for values in self.sweep.values()):
            raise ValueError("every swept key needs at least one value")
        if self.combine == "zip" and len({len(v) for v in self.sweep.values()}) > 1:
            raise ValueError("combine: zip needs lists of one length")
        return self


class Resources(_Strict):
    num_cpus: float = Field(1.0, gt=0, description="CPU cores one run reserves (and KISS-ICP's threads)")
    memory_gb: float = Field(4.0, gt=0, description="memory one run reserves (GiB)")


class PlanFile(_Strict):
    recordings: list[Recording] = Field(min_length=1)
    configurations: list[Configuration] = Field(default_factory=lambda: [Configuration(name="default")])
    name: str = Field("{recording}-{configuration}", description="run folder name; swept values are appended")
    resources: Resources = Resources()
    retries: int = Field(2, ge=0, description="retries of a run whose worker died (killed, out of memory)")


@dataclass(frozen=True)
class BatchRun:
    """One (recording, configuration, swept values) run; paths absolute."""

    name: str
    recording: str
    configuration: str
    data: Path
    dataset: str | None
    gt: Path | None
    start: int
    max_frames: int | None
    preset: str | None
    config_file: Path | None
    settings: dict[str, Any] = field(default_factory=dict)  # `set` and the swept values
    swept: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Plan:
    runs: list[BatchRun]
    resources: Resources
    retries: int
    swept_keys: list[str]


def _sweep_points(configuration: Configuration) -> list[dict[str, Any]]:
    keys = list(configuration.sweep)
    if not keys:
        return [{}]
    lists = [configuration.sweep[k] for k in keys]
    rows = zip(*lists) if configuration.combine == "zip" else itertools.product(*lists)
    return [dict(zip(keys, row)) for row in rows]


def _value_text(value: Any) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(value))


def parse_plan(text: str, source: Path) -> Plan:
    """The plan in ``text`` (read from ``source``: relative paths start at its folder), expanded."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(source, f"not valid YAML: {exc}".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise InputError(source, "a batch plan is a mapping with recordings: and configurations:")
    try:
        plan = PlanFile.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(source, f"invalid plan at {where}: {first['msg']}") from None
    base = source.resolve().parent
    for entry in [r.path for r in plan.recordings] + [r.gt for r in plan.recordings if r.gt] + [
            c.config for c in plan.configurations if c.config]:
        if "\0" in entry:
            raise InputError(source, f"path {entry!r} holds a NUL character")
    names = [r.name for r in plan.recordings]
    for kind, seen in (("recording", names), ("configuration", [c.name for c in plan.configurations])):
        duplicate = next((n for n in seen if seen.count(n) > 1), None)
        if duplicate is not None:
            raise InputError(source, f"two {kind}s are named {duplicate!r}")
    runs: list[BatchRun] = []
    for configuration in plan.configurations:
        unknown = sorted(set(configuration.recordings or []) - set(names))
        if unknown:
            raise InputError(source, f"configuration {configuration.name!r} names unknown recordings {unknown}")
        for recording in plan.recordings:
            if configuration.recordings is not None and recording.name not in configuration.recordings:
                continue
            for point in _sweep_points(configuration):
                try:
                    name = plan.name.format(recording=recording.name, configuration=configuration.name)
                except (KeyError, IndexError, ValueError, AttributeError, TypeError) as exc:
                    raise InputError(source, f"name: {plan.name!r} may use {{recording}} and {{configuration}} "
                                             f"only ({exc})") from None
                name += "".join(f"-{key.rsplit('.', 1)[-1]}={_value_text(v)}" for key, v in point.items())
                if not _RUN_NAME.match(name) or name in (".", "..") or len(name) > 200:
                    raise InputError(source, f"run name {name!r} (from name: {plan.name!r}) is not a plain folder "
                                             "name: use letters, digits, '_', '.', '-'")
                runs.append(BatchRun(
                    name=name, recording=recording.name, configuration=configuration.name,
                    data=(base / recording.path).resolve(), dataset=recording.dataset,
                    gt=(base / recording.gt).resolve() if recording.gt else None, start=recording.start,
                    max_frames=recording.max_frames, preset=configuration.preset,
                    config_file=(base / configuration.config).resolve() if configuration.config else None,
                    settings={**configuration.set, **point}, swept=point))
    duplicate = next((r.name for r in runs if [x.name for x in runs].count(r.name) > 1), None)
    if duplicate is not None:
        raise InputError(source, f"two runs are named {duplicate!r}: change name: or the configuration names")
    if not runs:
        raise InputError(source, "the plan expands to no run")
    swept_keys = sorted({key for run in runs for key in run.swept})
    return Plan(runs, plan.resources, plan.retries, swept_keys)
