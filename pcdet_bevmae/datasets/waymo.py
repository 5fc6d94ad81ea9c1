"""OpenPCDet's processed-Waymo layout, read without labels.

DATA_PATH/ImageSets/{train,val}.txt lists the sequences; DATA_PATH/PROCESSED_DATA_TAG/<sequence>/ holds
<sequence>.pkl (per-frame infos) and %04d.npy scans [N, 6] = x, y, z, intensity, elongation, NLZ flag.
"""
import pickle
from pathlib import Path

import numpy as np

from .dataset import BadSampleError, PretrainDataset
from .io import load_scan


class WaymoDataset(PretrainDataset):
    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        super().__init__(dataset_cfg, class_names, training, root_path, logger)
        self.data_path = self.root_path / dataset_cfg.PROCESSED_DATA_TAG
        split = dataset_cfg.DATA_SPLIT[self.mode]
        split_file = self.root_path / "ImageSets" / f"{split}.txt"
        if not split_file.is_file():
            raise FileNotFoundError(f"{split_file} not found: DATA_CONFIG.DATA_PATH must hold ImageSets/{split}.txt "
                                    "(OpenPCDet's processed-Waymo layout; `python tools/make_demo_data.py` writes one)")
        sequences = [line.strip() for line in split_file.read_text().splitlines() if line.strip()]
        self.infos = self._load_infos(sequences)
        interval = dataset_cfg.SAMPLED_INTERVAL[self.mode]
        self.infos = self.infos[::interval]
        if not self.infos:
            raise ValueError(f"no frames found for split {split!r} under {self.data_path}")
        if logger is not None:
            logger.info(f"Waymo {split}: {len(sequences)} sequences, {len(self.infos)} frames "
                        f"(SAMPLED_INTERVAL {interval})")

    def _sequence_dir(self, name):
        stem = Path(name).stem
        candidates = [stem] + [prefix + stem for prefix in ("training_", "validation_", "testing_")]
        candidates += [c.replace("_with_camera_labels", "") for c in candidates]
        for candidate in candidates:
            if (self.data_path / candidate / f"{candidate}.pkl").is_file():
                return self.data_path / candidate, candidate
        return None, stem

    def _load_infos(self, sequences):
        infos, missing = [], []
        for name in sequences:
            seq_dir, seq_name = self._sequence_dir(name)
            if seq_dir is None:
                missing.append(name)
                continue
            pkl = seq_dir / f"{seq_name}.pkl"
            try:
                with open(pkl, "rb") as f:
                    infos.extend(pickle.load(f))
            except (OSError, pickle.UnpicklingError, EOFError) as err:
                raise ValueError(f"{pkl}: unreadable info file ({type(err).__name__}: {err}); re-create it with "
                                 f"`python tools/create_infos.py waymo --raw RAW --out {self.root_path}` (a sequence "
                                 "whose info file does not load is converted again)") from err
        if missing and self.logger is not None:
            self.logger.warning(f"{len(missing)} sequences listed but not processed, e.g. {missing[:3]}")
        return infos

    def __len__(self):
        return len(self.infos)

    def get_lidar(self, sequence_name, sample_idx):
        path = self.data_path / sequence_name / f"{sample_idx:04d}.npy"
        if not path.is_file():
            raise BadSampleError(path, "file missing")
        points_all = load_scan(path, 6)
        points, nlz_flag = points_all[:, 0:5], points_all[:, 5]
        if not self.dataset_cfg.get("DISABLE_NLZ_FLAG_ON_POINTS", False):
            points = points[nlz_flag == -1]
        for dim in self.dataset_cfg.get("POINTS_TANH_DIM", [3]):
            points[:, dim] = np.tanh(points[:, dim])
        return points

    def get_sample(self, index, context=None):
        info = self.infos[index]
        pc_info = info["point_cloud"]
        points = self.get_lidar(pc_info["lidar_sequence"], pc_info["sample_idx"])
        return {"points": points, "frame_id": info["frame_id"], "metadata": info.get("metadata", {})}
