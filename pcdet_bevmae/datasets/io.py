"""Reading scan files, with errors that name the file and what is wrong with it."""
import hashlib
from pathlib import Path

import numpy as np

from ..config import ConfigError
from .dataset import BadSampleError


def source_columns(dataset_cfg, columns, source):
    """The indices of POINT_FEATURE_ENCODING.src_feature_list among a reader's `columns`, or a ConfigError naming
    the features that `source` (e.g. "KITTI", "nuScenes") does not have."""
    src = list(dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)
    unknown = [name for name in src if name not in columns]
    if unknown:
        raise ConfigError(f"DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list: {unknown} are not {source} "
                          f"features; its reader gives {list(columns)}")
    return np.array([list(columns).index(name) for name in src])


def load_scan(path, num_columns):
    """A float32 [N, num_columns] scan from `.npy` or raw float32 `.bin`."""
    path = Path(path)
    try:
        if path.suffix == ".npy":
            points = np.load(path, allow_pickle=False)
        elif path.suffix == ".bin":
            size = path.stat().st_size
            if size % 4:
                raise BadSampleError(path, f"{size} bytes is not a whole number of float32 values (a truncated or "
                                           "damaged file)")
            points = np.fromfile(path, dtype=np.float32)
            if points.size % num_columns:
                raise BadSampleError(path, f"{points.size} floats is not a multiple of {num_columns} columns; "
                                           "set the dataset's feature list to the file's channel count")
            points = points.reshape(-1, num_columns)
        else:
            raise BadSampleError(path, "unknown scan format (expected .npy or .bin)")
    except BadSampleError:
        raise
    except (OSError, ValueError, EOFError) as err:
        raise BadSampleError(path, f"unreadable ({type(err).__name__}: {err})") from err
    if points.ndim != 2 or points.shape[1] != num_columns:
        raise BadSampleError(path, f"shape {points.shape}, expected [N, {num_columns}]; set the dataset's feature "
                                   "list to the file's channel count")
    if len(points) == 0:
        raise BadSampleError(path, "no points")
    return np.ascontiguousarray(points, dtype=np.float32)


def file_sha256(path):
    """SHA-256 (hex) of a file's bytes, read in blocks."""
    sha = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            sha.update(block)
    return sha.hexdigest()
