"""A folder of raw scans (`.bin` float32 N×C or `.npy`), e.g. a fleet's unlabelled logs.

DATA_PATH holds the scans (searched recursively). DATA_CONFIG.COLUMNS names the C columns of each file, in order
(`--set DATA_CONFIG.COLUMNS x,y,z,intensity`); without it POINT_FEATURE_ENCODING.src_feature_list does.
`datasets/preflight.py` compares every file's channel count with it before training starts.
"""
import os
from pathlib import Path

from ..config import ConfigError
from ..schema import apply_columns, resolve
from .dataset import PretrainDataset
from .io import load_scan


def data_path_problem(path, given=None):
    """Why `path` cannot be a folder of scans (a sentence naming it), or None."""
    shown = f"{given!r} (here {path})" if given is not None and str(given) != str(path) else f"{path}"
    if not path.exists():
        return f"DATA_CONFIG.DATA_PATH {shown} does not exist; give the folder holding the scans"
    if not path.is_dir():
        return f"DATA_CONFIG.DATA_PATH {shown} is a file, not a folder; give the folder holding the scans"
    if not os.access(path, os.R_OK | os.X_OK):
        return f"DATA_CONFIG.DATA_PATH {shown} cannot be read (permission denied)"
    return None


def list_scans(root, suffixes):
    """Every file under `root` (recursively) ending in one of `suffixes`, sorted."""
    suffixes = tuple(suffixes)
    found = []
    for folder, dirs, files in os.walk(root, followlinks=True):
        dirs.sort()
        found += [os.path.join(folder, name) for name in files if name.endswith(suffixes)]
    return sorted(Path(p) for p in found if os.path.isfile(p))


class FolderDataset(PretrainDataset):
    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        apply_columns(dataset_cfg)
        if "src_feature_list" not in dataset_cfg.POINT_FEATURE_ENCODING:
            raise ConfigError("DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list is missing: name the files' "
                              "columns with --set DATA_CONFIG.COLUMNS x,y,z,intensity")
        super().__init__(dataset_cfg, class_names, training, root_path, logger)
        problem = data_path_problem(self.root_path, dataset_cfg.get("DATA_PATH"))
        if problem:
            raise FileNotFoundError(problem)
        self.suffixes = list(resolve("folder", dataset_cfg).SUFFIXES)
        self.all_files = list_scans(self.root_path, self.suffixes)
        if not self.all_files:
            raise FileNotFoundError(f"DATA_CONFIG.DATA_PATH {self.root_path} holds no {' or '.join(self.suffixes)} "
                                    "files (searched recursively); give the folder holding the scans")
        interval = dataset_cfg.get("SAMPLED_INTERVAL", {}).get(self.mode, 1)
        self.files = self.all_files[::interval]
        self.columns = list(dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)
        self.num_columns = len(self.columns)
        if logger is not None:
            used = list(dataset_cfg.POINT_FEATURE_ENCODING.used_feature_list)
            logger.info(f"Folder dataset {self.root_path}: {len(self.files)} of {len(self.all_files)} scans "
                        f"(SAMPLED_INTERVAL {interval}), columns {self.columns}, encoder features {used}")

    def __len__(self):
        return len(self.files)

    def get_sample(self, index, context=None):
        path = self.files[index]
        return {"points": load_scan(path, self.num_columns), "frame_id": str(path.relative_to(self.root_path))}
