"""Dataset loaders and the registry that picks one from a path."""

from __future__ import annotations

from pathlib import Path

from slam_app.config import DatasetConfig
from slam_app.datasets.base import Dataset
from slam_app.datasets.euroc import EurocDataset
from slam_app.datasets.kitti_images import KittiImagesDataset
from slam_app.datasets.kitti_odometry import KittiOdometryDataset
from slam_app.datasets.manifest import ManifestDataset
from slam_app.datasets.rosbag import RosbagDataset
from slam_app.datasets.scan_folder import ScanFolderDataset
from slam_app.datasets.sim_folder import SimDataset
from slam_app.errors import InputError

#: Tried in this order when guessing: the most specific layouts first.
LOADERS: dict[str, type[Dataset]] = {
    cls.name: cls for cls in (ManifestDataset, SimDataset, KittiOdometryDataset, KittiImagesDataset, EurocDataset,
                              RosbagDataset, ScanFolderDataset)
}


def guess_loader(path: Path) -> type[Dataset]:
    for cls in LOADERS.values():
        if cls.accepts(path):
            return cls
    raise InputError(path, f"no loader recognises this path (loaders: {', '.join(LOADERS)}); "
                           "see `slam-app datasets`")


def open_dataset(path: str | Path, config: DatasetConfig | None = None) -> Dataset:
    """Open ``path`` with the loader named in ``config.name``, or the one that accepts it."""
    config = config or DatasetConfig()
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or directory")
    if config.name is not None:
        if config.name not in LOADERS:
            raise InputError(None, f"unknown dataset loader {config.name!r} (loaders: {', '.join(LOADERS)})")
        cls = LOADERS[config.name]
    else:
        cls = guess_loader(path)
    return cls(path, config)


__all__ = ["Dataset", "LOADERS", "guess_loader", "open_dataset"]
