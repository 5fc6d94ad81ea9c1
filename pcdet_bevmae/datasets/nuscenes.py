"""OpenPCDet's nuScenes layout, read without labels, with multi-sweep merging.

DATA_PATH/VERSION holds the info files named by INFO_PATH (`nuscenes_infos_10sweeps_{train,val}.pkl`, written
by OpenPCDet or by `tools/create_infos.py nuscenes`) and the scans they point to, relative to that folder:
`samples/LIDAR_TOP/*.pcd.bin` and `sweeps/LIDAR_TOP/*.pcd.bin`, float32 x, y, z, intensity (0-255), ring.

A sample is the key frame (time lag 0, every point kept) plus MAX_SWEEPS - 1 of the info's sweeps, each with the
points within 1 m of the sensor in x and y removed, its xyz moved into the key frame's lidar frame by the
sweep's `transform_matrix` (None: already there) and a 5th column holding its `time_lag` in seconds. With
MAX_SWEEPS below the number of sweeps + 1, a random subset is taken (as OpenPCDet does), drawn from the
sample's own random stream so that a run repeats exactly. A missing sweep file is skipped and counted; a
missing or unreadable key frame makes the sample bad (it is replaced).

DROP_REPEATED_SWEEPS (default False, as in OpenPCDet): when a scene's history runs out the infos repeat a sweep, and
a scene's first frame lists itself 9 times, so its points are merged 10 times over; True merges each file once.
"""
import pickle
from pathlib import Path

import numpy as np

from ..config import ConfigError
from ..processor.sample_rng import STREAM_SWEEPS
from ..schema import resolve
from .dataset import PretrainDataset
from .io import load_scan, source_columns

EGO_RADIUS = 1.0
NUM_BIN_COLUMNS = 5  # x, y, z, intensity, ring
MERGED_COLUMNS = ("x", "y", "z", "intensity", "timestamp")
SWEEP_CHECK_INFOS = 20


def remove_ego_points(points, radius=EGO_RADIUS):
    """Drop points with |x| < radius and |y| < radius (the ego vehicle's own returns)."""
    keep = ~((np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius))
    return points[keep]


def transform_points(xyz, matrix):
    """xyz [N, 3] through a 4x4 homogeneous transform (computed in float64, returned as float32)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    return (xyz.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]).astype(np.float32)


def choose_sweeps(num_sweeps, max_sweeps, rng):
    """Indices of the sweeps merged with the key frame: all of them when MAX_SWEEPS - 1 covers the list, else a
    random subset without replacement (ascending, nearest first as the infos list them)."""
    wanted = max_sweeps - 1
    if wanted >= num_sweeps:
        return np.arange(num_sweeps)
    return np.sort(rng.choice(num_sweeps, wanted, replace=False))


class NuScenesDataset(PretrainDataset):
    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        super().__init__(dataset_cfg, class_names, training, root_path, logger)
        self.version = resolve("nuscenes", dataset_cfg).VERSION
        self.data_root = self.root_path / self.version
        self.max_sweeps = int(dataset_cfg.get("MAX_SWEEPS", 1))
        if self.max_sweeps < 1:
            raise ConfigError(f"DATA_CONFIG.MAX_SWEEPS = {self.max_sweeps}: at least 1 (the key frame)")
        self.columns = source_columns(dataset_cfg, MERGED_COLUMNS, "nuScenes")
        if dataset_cfg.get("BALANCED_RESAMPLING", False) and logger is not None:
            logger.warning("DATA_CONFIG.BALANCED_RESAMPLING is ignored: class-balanced resampling needs labels; "
                           "pre-training sees every frame once per epoch")

        self.infos = self._load_infos(dataset_cfg.INFO_PATH[self.mode])
        interval = dataset_cfg.get("SAMPLED_INTERVAL", {}).get(self.mode, 1)
        self.infos = self.infos[::interval]
        if not self.infos:
            raise ValueError(f"no frames in {list(dataset_cfg.INFO_PATH[self.mode])} under {self.data_root}: no scene "
                             "on disk is in that split; for pre-training build infos of every scene on disk "
                             f"(`python tools/create_infos.py nuscenes --root {self.root_path} --version "
                             f"{self.version} --split all`) and add --set DATA_CONFIG.INFO_PATH.{self.mode} "
                             f"nuscenes_infos_{self.max_sweeps}sweeps_all.pkl")
        # OpenPCDet merges what the infos list, repeats included: the first frame of a scene lists itself 9 times
        # (so its points are there 10 times), the next ones repeat their earliest sweep. True merges each file once.
        self.drop_repeated_sweeps = self.data_settings.DROP_REPEATED_SWEEPS
        self.missing_sweeps = 0
        available = min(len(info.get("sweeps", [])) for info in self.infos) + 1
        if logger is not None:
            logger.info(f"nuScenes {self.version} {self.mode}: {len(self.infos)} frames (SAMPLED_INTERVAL {interval}), "
                        f"key frame + {min(self.max_sweeps, available) - 1} sweeps each")
            if self.max_sweeps > available:
                logger.warning(f"DATA_CONFIG.MAX_SWEEPS = {self.max_sweeps} but some infos list only "
                               f"{available - 1} sweeps: those frames merge all they have")
            self._check_sweep_files(logger)

    def _load_infos(self, names):
        infos = []
        for name in names:
            path = self.data_root / name
            if not path.is_file():
                raise FileNotFoundError(
                    f"{path} not found: DATA_CONFIG.DATA_PATH/VERSION must hold the info files of INFO_PATH; build "
                    f"them with `python tools/create_infos.py nuscenes --root {self.root_path} "
                    f"--version {self.version}` (add --split all for one file of every scene on disk, then --set "
                    f"DATA_CONFIG.INFO_PATH.{self.mode} nuscenes_infos_{self.max_sweeps}sweeps_all.pkl)")
            try:
                with open(path, "rb") as f:
                    loaded = pickle.load(f)
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as err:
                raise ValueError(f"{path}: unreadable info file ({type(err).__name__}: {err}); re-create it with "
                                 f"`python tools/create_infos.py nuscenes --root {self.root_path} --version "
                                 f"{self.version}`") from err
            if not isinstance(loaded, list) or (loaded and "lidar_path" not in loaded[0]):
                raise ValueError(f"{path}: not a list of nuScenes infos (no 'lidar_path'); re-create it")
            infos.extend(loaded)
        return infos

    def _check_sweep_files(self, logger):
        """Warn up front when the sweep files the infos name are not on disk (a partial download)."""
        picks = np.linspace(0, len(self.infos) - 1, min(SWEEP_CHECK_INFOS, len(self.infos))).astype(int)
        paths = {sweep["lidar_path"] for i in picks for sweep in self.infos[i].get("sweeps", [])[:self.max_sweeps - 1]}
        missing = sorted(p for p in paths if not (self.data_root / p).is_file())
        if missing:
            logger.warning(f"{len(missing)} of {len(paths)} sweep files named by {len(picks)} sampled infos are "
                           f"missing (e.g. {self.data_root / missing[0]}); missing sweeps are skipped, so those "
                           "frames have fewer points than MAX_SWEEPS implies")

    def __len__(self):
        return len(self.infos)

    def _note_missing(self, path):
        self.missing_sweeps += 1
        count = self.missing_sweeps
        if self.logger is not None and str(count).rstrip("0") == "1":  # 1, 10, 100, ...
            self.logger.warning(f"{count} sweep file(s) missing so far in this process and skipped, e.g. {path}")

    def get_lidar_with_sweeps(self, index, context=None):
        """[N, 5] float32: x, y, z, intensity, time lag (s) of the key frame and the sweeps chosen by the
        context's STREAM_SWEEPS."""
        info = self.infos[index]
        points = load_scan(self.data_root / info["lidar_path"], NUM_BIN_COLUMNS)[:, :4]
        parts, lags = [points], [np.zeros(len(points), dtype=np.float32)]
        sweeps = info.get("sweeps", [])
        merged = {info["lidar_path"]}
        if self.max_sweeps > 1 and sweeps:
            context = self.sample_context(index) if context is None else context
            for k in choose_sweeps(len(sweeps), self.max_sweeps, context.rng(STREAM_SWEEPS)):
                sweep = sweeps[k]
                if self.drop_repeated_sweeps:
                    if sweep["lidar_path"] in merged:
                        continue
                    merged.add(sweep["lidar_path"])
                path = self.data_root / sweep["lidar_path"]
                if not path.is_file():
                    self._note_missing(path)
                    continue
                sweep_points = remove_ego_points(load_scan(path, NUM_BIN_COLUMNS)[:, :4])
                if sweep.get("transform_matrix") is not None:
                    sweep_points[:, :3] = transform_points(sweep_points[:, :3], sweep["transform_matrix"])
                parts.append(sweep_points)
                lags.append(np.full(len(sweep_points), sweep["time_lag"], dtype=np.float32))
        return np.concatenate([np.concatenate(parts), np.concatenate(lags)[:, None]], axis=1)

    def get_sample(self, index, context=None):
        info = self.infos[index]
        points = self.get_lidar_with_sweeps(index, context)
        return {"points": np.ascontiguousarray(points[:, self.columns]), "frame_id": Path(info["lidar_path"]).stem,
                "metadata": {"token": info.get("token")}}
