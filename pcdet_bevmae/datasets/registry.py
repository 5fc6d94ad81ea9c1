"""The readers a config's DATASET (or a CombinedDataset source's) names, and where a DATA_PATH resolves."""
from pathlib import Path

from .folder import FolderDataset
from .kitti import KittiDataset
from .nuscenes import NuScenesDataset
from .waymo import WaymoDataset

# name -> reader class: the per-format datasets, each a CombinedDataset source can name. The package's
# `datasets.__all__` is a copy with CombinedDataset beside them.
READERS = {"WaymoDataset": WaymoDataset, "FolderDataset": FolderDataset, "NuScenesDataset": NuScenesDataset,
           "KittiDataset": KittiDataset}


def resolve_data_path(data_path, root_dir=None):
    """Absolute as given; a relative path is tried in the working directory, then under the project root."""
    path = Path(data_path).expanduser()
    if path.is_absolute() or path.exists() or root_dir is None:
        return path
    candidate = Path(root_dir) / path
    return candidate if candidate.exists() else path
