"""The sensor profile of a recording (its first scans measured) and the configuration that
follows from it: the settings the user's configuration leaves unset take the profile's values."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from slam_app.config import SlamConfig, is_set, with_unset
from slam_app.datasets.base import Dataset
from slam_app.errors import InputError
from slam_app.lidar.sensor_defaults import DerivedSetting, sensor_settings
from slam_app.lidar.sensor_profile import SensorProfile, measure_profile
from slam_app.types import LidarScan

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProfiledConfig:
    """``config`` with the profile's settings applied; ``derived`` the settings it took from the
    profile, ``kept`` the sensor-dependent keys the configuration set itself (they win)."""

    config: SlamConfig
    profile: SensorProfile | None
    derived: list[DerivedSetting] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """metrics.json's ``sensor_profile``."""
        if self.profile is None:
            return {"measured": False}
        return {"measured": True, **self.profile.as_dict(),
                "settings": [{"key": s.key, "value": s.value, "why": s.why} for s in self.derived],
                "set_by_config": self.kept}


def profile_config(dataset: Dataset, config: SlamConfig, start: int = 0) -> ProfiledConfig:
    """Measure the sensor on the first ``lidar.profile_scans`` scans from ``start`` and apply
    what follows to the settings ``config`` leaves unset (none when the profile is off or the
    recording has no lidar, or none of those scans can be read)."""
    count = config.lidar.profile_scans
    if count == 0 or not dataset.has_lidar:
        return ProfiledConfig(config, None)
    scans = [item for item in dataset.stream(start, count) if isinstance(item, LidarScan)]
    if not scans:  # unreadable: mapping reports them (the bad-scan policy), each naming its file
        log.warning("%s: none of the first %d scans could be read: no sensor profile", dataset.path, count)
        return ProfiledConfig(config, None)
    try:
        profile = measure_profile(scans, dataset.nominal_stamps)
    except InputError as error:
        raise InputError(error.path or dataset.path, error.message) from None
    settings = sensor_settings(profile)
    updated, taken = with_unset(config, {s.key: s.value for s in settings})
    derived = [s for s in settings if s.key in taken]
    kept = [s.key for s in settings if is_set(config, s.key)]
    log.info("%s", profile.describe())
    for setting in derived:
        log.info("from the sensor profile: %s = %s (%s)", setting.key, setting.value, setting.why)
    return ProfiledConfig(updated, profile, derived, kept)
