"""KITTI object detection in OpenPCDet's layout (`data/kitti`), read for pre-training, labels optional.

    DATA_PATH/ImageSets/{train,val,test}.txt       frame ids (optional: see DATA_SPLIT)
    DATA_PATH/training/velodyne/<id>.bin           float32 [N, 4]: x, y, z, reflectance (0-1), LiDAR frame
    DATA_PATH/training/{calib,label_2,image_2}/    <id>.txt, <id>.txt, <id>.png (testing/: no label_2)
    DATA_PATH/kitti_infos_{train,val,test}.pkl     OpenPCDet's infos (optional)

DATA_SPLIT[mode] names one split or several (a list, or `training,testing` as one comma-separated string),
whose frames are read in turn. A name is
- a split list `ImageSets/<name>.txt`: its ids, in `training/` (`testing/` for `test`, as OpenPCDet);
- else a folder `DATA_PATH/<name>` holding `velodyne/`: every `.bin` of it (`training`, `testing`: every scan,
  labelled or not, for pre-training; `.` when DATA_PATH itself holds velodyne/, calib/, label_2/).
With one split name that is not such a folder and INFO_PATH[mode]'s files present, the frames are the infos'
(`point_cloud.lidar_idx`, `image.image_shape`, `annos`), as OpenPCDet reads them; the infos are not needed.
Listed frames whose scan is missing are skipped and counted (one warning).

FOV_POINTS_ONLY (OpenPCDet's switch, default True): keep the points that project into camera 2's image (calib's
P2, R0_rect, Tr_velo_to_cam; the image size from the info, else image_2/<id>.png's header, else IMAGE_SHAPE,
default [375, 1242] = height, width, counted). READ_LABELS (default False): each info gets `annos` from label_2 +
calib (kitti_calib.label_annos: name, gt_boxes_lidar, num_points_in_gt; DontCare dropped), reading every scan
once at the start; infos that already carry annos keep them (aligned, DontCare dropped). Pre-training reads no
labels. A missing or corrupt scan or calib makes the sample bad (replaced and counted); a bad label file, info
file or split list stops the start with the file named.
"""
import pickle

import numpy as np

from ..config import ConfigError
from ..schema import resolve
from .dataset import BadSampleError, PretrainDataset
from .io import load_scan, source_columns
from .kitti_calib import (KittiFileError, calib_from_info, fov_mask, label_annos, normalise_info_annos, png_shape,
                          read_calib, read_label)

KITTI_COLUMNS = ("x", "y", "z", "intensity")
LABELLED_FOLDER = "training"
POINT_BYTES = 4 * len(KITTI_COLUMNS)


def split_names(value, where="DATA_CONFIG.DATA_SPLIT"):
    """DATA_SPLIT[mode] as a list of names: one name, a list, or names joined by commas."""
    if isinstance(value, str):
        names = [n.strip() for n in value.strip().strip("[]").split(",")]
    elif isinstance(value, (list, tuple)):
        names = [str(n).strip() for n in value]
    else:
        raise ConfigError(f"{where} = {value!r}: a split name (train, val, test, training, testing) or a list")
    names = [n.strip("'\"") for n in names if n.strip("'\"")]
    if not names:
        raise ConfigError(f"{where} = {value!r}: name at least one split")
    return names


def frame_id_of(folder, idx):
    """OpenPCDet's id for frames of training/ (and of DATA_PATH itself), `<folder>_<id>` for other folders."""
    return idx if folder in (LABELLED_FOLDER, ".") else f"{folder.replace('/', '_')}_{idx}"


def make_info(folder, idx, image_shape=None, annos=None):
    info = {"frame_id": frame_id_of(folder, idx), "split_dir": folder,
            "point_cloud": {"num_features": 4, "lidar_idx": idx}, "image": {"image_shape": image_shape}}
    if annos is not None:
        info["annos"] = annos
    return info


class KittiDataset(PretrainDataset):
    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        super().__init__(dataset_cfg, class_names, training, root_path, logger)
        if not self.root_path.is_dir():
            raise FileNotFoundError(f"DATA_CONFIG.DATA_PATH {self.root_path} is not a folder; give OpenPCDet's "
                                    "data/kitti (ImageSets/, training/, testing/) or a folder holding velodyne/")
        self.columns = source_columns(dataset_cfg, KITTI_COLUMNS, "KITTI")
        option = resolve("kitti", dataset_cfg)
        self.fov_only, self.read_labels = bool(option.FOV_POINTS_ONLY), bool(option.READ_LABELS)
        self.default_image_shape = tuple(int(v) for v in option.IMAGE_SHAPE)
        self.splits = split_names(dataset_cfg.DATA_SPLIT[self.mode], f"DATA_CONFIG.DATA_SPLIT.{self.mode}")
        self.default_shape_frames = 0
        infos, source = self._list_frames()
        infos = self._drop_missing_scans(infos)
        interval = dataset_cfg.get("SAMPLED_INTERVAL", {}).get(self.mode, 1)
        self.infos = infos[::interval]
        if not self.infos:
            raise ValueError(f"no KITTI frames for DATA_SPLIT.{self.mode} {self.splits} under {self.root_path}")
        if self.read_labels:
            self._add_labels()
        if logger is not None:
            logger.info(f"KITTI {self.mode} {self.splits}: {len(self.infos)} frames from {source} (SAMPLED_INTERVAL "
                        f"{interval}), FOV_POINTS_ONLY {self.fov_only}, labels "
                        f"{sum('annos' in info for info in self.infos)}")

    # ------------------------------------------------------------------------------------------- frames

    def _folder_of(self, name):
        """The folder a split name reads every scan of, or None when it is a split list's name."""
        if (self.root_path / "ImageSets" / f"{name}.txt").is_file():
            return None
        return name if (self.root_path / name / "velodyne").is_dir() else None

    def _split_frames(self, name):
        folder = self._folder_of(name)
        if folder is not None:
            ids = sorted(p.stem for p in (self.root_path / folder / "velodyne").glob("*.bin"))
            return [make_info(folder, idx) for idx in ids]
        split_file = self.root_path / "ImageSets" / f"{name}.txt"
        if not split_file.is_file():
            raise FileNotFoundError(
                f"DATA_CONFIG.DATA_SPLIT.{self.mode} {name!r}: neither {split_file} nor the folder "
                f"{self.root_path / name / 'velodyne'} exists; copy OpenPCDet's data/kitti/ImageSets next to "
                "training/, or name folders holding velodyne/ (e.g. --set DATA_CONFIG.DATA_SPLIT.train "
                "training,testing for every scan)")
        try:
            ids = [line.strip() for line in split_file.read_text().splitlines() if line.strip()]
        except (OSError, UnicodeDecodeError) as err:
            raise ValueError(f"{split_file}: unreadable split list ({type(err).__name__}: {err})") from err
        folder = "testing" if name == "test" else LABELLED_FOLDER
        return [make_info(folder, idx) for idx in ids]

    def _info_files(self):
        if len(self.splits) != 1 or self._folder_of(self.splits[0]) is not None:
            return []
        return [self.root_path / name for name in self.dataset_cfg.get("INFO_PATH", {}).get(self.mode, [])
                if (self.root_path / name).is_file()]

    def _list_frames(self):
        """(infos, where they came from): OpenPCDet's info files when present, else the split lists / folders."""
        files = self._info_files()
        if not files:
            return [info for name in self.splits for info in self._split_frames(name)], \
                ", ".join(f"{n}/velodyne" if self._folder_of(n) else f"ImageSets/{n}.txt" for n in self.splits)
        folder = "testing" if self.splits[0] == "test" else LABELLED_FOLDER
        infos = []
        for path in files:
            try:
                with open(path, "rb") as f:
                    loaded = pickle.load(f)
            except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as err:
                raise ValueError(f"{path}: unreadable info file ({type(err).__name__}: {err}); re-create it with "
                                 "OpenPCDet's `python -m pcdet.datasets.kitti.kitti_dataset create_kitti_infos "
                                 "tools/cfgs/dataset_configs/kitti_dataset.yaml`, or remove it to read "
                                 "ImageSets/ instead") from err
            if not isinstance(loaded, list) or (loaded and "point_cloud" not in loaded[0]):
                raise ValueError(f"{path}: not a list of KITTI infos (no 'point_cloud'); re-create it or remove it")
            for raw in loaded:
                shape = raw.get("image", {}).get("image_shape")
                annos = normalise_info_annos(raw["annos"]) if "annos" in raw else None
                info = make_info(folder, str(raw["point_cloud"]["lidar_idx"]),
                                 None if shape is None else tuple(int(v) for v in shape), annos)
                if "calib" in raw:
                    info["calib"] = calib_from_info(raw["calib"])
                infos.append(info)
        return infos, ", ".join(p.name for p in files)

    def _drop_missing_scans(self, infos):
        present = [self.scan_path(info).is_file() for info in infos]
        missing = [info for info, ok in zip(infos, present) if not ok]
        if missing and self.logger is not None:
            self.logger.warning(f"{len(missing)} of {len(infos)} listed KITTI frames have no scan and are skipped, "
                                f"e.g. {self.scan_path(missing[0])}")
        return [info for info, ok in zip(infos, present) if ok]

    # ------------------------------------------------------------------------------------------- files

    def frame_file(self, info, kind, suffix):
        return self.root_path / info["split_dir"] / kind / f"{info['point_cloud']['lidar_idx']}{suffix}"

    def scan_path(self, info):
        return self.frame_file(info, "velodyne", ".bin")

    def get_calib(self, info):
        if "calib" in info:
            return info["calib"]
        path = self.frame_file(info, "calib", ".txt")
        if not path.is_file():
            raise BadSampleError(path, "calib file missing (FOV_POINTS_ONLY and labels need P2, R0_rect, "
                                       "Tr_velo_to_cam); or set DATA_CONFIG.FOV_POINTS_ONLY False")
        try:
            return read_calib(path)
        except KittiFileError as err:
            raise BadSampleError(err.path, err.reason) from err

    def image_shape(self, info):
        """(height, width) of camera 2's image: the info's, else the PNG's header, else IMAGE_SHAPE (counted)."""
        if info["image"]["image_shape"] is not None:
            return info["image"]["image_shape"]
        path = self.frame_file(info, "image_2", ".png")
        if path.is_file():
            try:
                return png_shape(path)
            except KittiFileError as err:
                raise BadSampleError(err.path, err.reason) from err
        self.default_shape_frames += 1
        count = self.default_shape_frames
        if self.logger is not None and str(count).rstrip("0") == "1":  # 1, 10, 100, ...
            self.logger.warning(f"{count} frame(s) so far without image_2/<id>.png: the field of view uses "
                                f"DATA_CONFIG.IMAGE_SHAPE {list(self.default_image_shape)}, e.g. for {path}")
        return self.default_image_shape

    def get_lidar(self, info):
        """[N, 4] x, y, z, intensity of the frame's scan, cropped to camera 2's view when FOV_POINTS_ONLY."""
        path = self.scan_path(info)
        if not path.is_file():
            raise BadSampleError(path, "file missing")
        size = path.stat().st_size
        if size % POINT_BYTES:
            raise BadSampleError(path, f"{size} bytes is not a whole number of KITTI points ({POINT_BYTES} bytes each: "
                                       "float32 x, y, z, reflectance); a truncated or damaged file")
        points = load_scan(path, len(KITTI_COLUMNS))
        if self.fov_only:
            points = points[fov_mask(points[:, :3], self.get_calib(info), self.image_shape(info))]
        return points

    # ------------------------------------------------------------------------------------------- labels

    def _add_labels(self):
        for info in self.infos:
            if "annos" in info:
                continue
            path = self.frame_file(info, "label_2", ".txt")
            if not path.is_file():
                raise FileNotFoundError(f"{path} not found: DATA_CONFIG.READ_LABELS needs label_2/ for every frame "
                                        f"(only {LABELLED_FOLDER}/ has labels); give labelled splits")
            try:
                objects = read_label(path)
                info["annos"] = label_annos(objects, self.get_calib(info), self.get_lidar(info)[:, :3])
            except (KittiFileError, BadSampleError) as err:
                raise ValueError(f"reading the labels of frame {info['frame_id']}: {err}") from err

    # ------------------------------------------------------------------------------------------- samples

    def __len__(self):
        return len(self.infos)

    def get_sample(self, index, context=None):
        info = self.infos[index]
        points = self.get_lidar(info)
        return {"points": np.ascontiguousarray(points[:, self.columns]), "frame_id": info["frame_id"],
                "metadata": {"split_dir": info["split_dir"], "lidar_idx": info["point_cloud"]["lidar_idx"]}}
