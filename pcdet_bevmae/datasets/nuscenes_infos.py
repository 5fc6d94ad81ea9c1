"""Build OpenPCDet's nuScenes info files from the raw nuScenes tables with the nuscenes-devkit.

    python tools/create_infos.py nuscenes --root data/nuscenes --version v1.0-trainval [--max_sweeps 10]

reads DATA_PATH/VERSION/VERSION/*.json (the tables) and writes DATA_PATH/VERSION/nuscenes_infos_<S>sweeps_<split>.pkl
(train and val; test for v1.0-test; the v1.0-mini scenes split into its mini_train / mini_val). A release none of
whose scenes on disk is in its splits (e.g. trainval scenes laid out as v1.0-mini) stops before writing, naming
the scenes and the release whose splits hold them. `--split all` writes every scene on disk, whatever the splits,
to one file, nuscenes_infos_<S>sweeps_all.pkl, for pre-training (which reads no labels). Each info has the
fields of OpenPCDet's infos: `lidar_path`, `cam_front_path`, `cam_intrinsic`, `token`, `sweeps`, `ref_from_car`,
`car_from_global`, `timestamp`, and, outside the test split, the boxes in the key frame's lidar frame
(`gt_boxes` [N, 9] x, y, z, dx, dy, dz, yaw, vx, vy; `gt_boxes_velocity`, `gt_names`, `gt_boxes_token`,
`num_lidar_pts`, `num_radar_pts`; boxes without lidar or radar points are left out).

Each info lists exactly S - 1 sweeps, nearest first, found by walking the lidar's `prev` chain (which also passes
through earlier key frames); each has `lidar_path`, `sample_data_token`, `transform_matrix` (4x4, sweep lidar ->
key-frame lidar), `global_from_car`, `car_from_current` and `time_lag` (s). When the history runs out the last
sweep is repeated; a frame with no history gets copies of itself with `transform_matrix` None and time lag 0.

This module imports only numpy and the devkit, so it runs in an environment of its own: the devkit pins
numpy < 2, and the training environment need not have it.
"""
import os
import pickle
import time
from functools import reduce
from pathlib import Path

import numpy as np

LIDAR = "LIDAR_TOP"
CAMERA = "CAM_FRONT"
# Scene splits of each release, as named in nuscenes.utils.splits.create_splits_scenes().
VERSION_SPLITS = {
    "v1.0-trainval": {"train": "train", "val": "val"},
    "v1.0-test": {"test": "test"},
    "v1.0-mini": {"train": "mini_train", "val": "mini_val"},
}
# nuScenes categories -> the 10 detection classes ('ignore' for the rest), as in the detection benchmark.
DETECTION_NAMES = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

ALL_SPLIT = "all"
SPLIT_CHOICES = ("official", ALL_SPLIT)

INSTALL_HINT = ("the nuScenes info builder needs the nuscenes-devkit: `pip install .[nuscenes]` (it pins numpy < 2; "
                "use an environment of its own, see the README)")


def info_file_name(max_sweeps, split):
    return f"nuscenes_infos_{max_sweeps}sweeps_{split}.pkl"


def resolve_dataroot(root, version):
    """The devkit's dataroot: DATA_PATH/VERSION in OpenPCDet's layout (tables in DATA_PATH/VERSION/VERSION);
    a nuScenes download used as is (tables in ROOT/VERSION) is accepted too."""
    root = Path(root)
    for dataroot in (root / version, root):
        if (dataroot / version / "sample.json").is_file():
            return dataroot
    raise FileNotFoundError(f"no nuScenes tables for {version}: expected {root / version / version}/sample.json "
                            f"(OpenPCDet's layout DATA_PATH/VERSION/VERSION/*.json)")


def _devkit():
    try:
        from nuscenes.nuscenes import NuScenes
        from nuscenes.utils.geometry_utils import transform_matrix
        from nuscenes.utils.splits import create_splits_scenes
        from pyquaternion import Quaternion
    except ImportError as err:
        raise ImportError(f"{INSTALL_HINT} ({err})") from err
    return NuScenes, transform_matrix, create_splits_scenes, Quaternion


def _relative(path, dataroot):
    return Path(path).relative_to(dataroot).as_posix()


def yaw_of(quaternion):
    """Heading of a rotation: the angle of its x axis in the xy plane."""
    x_axis = quaternion.rotation_matrix[:, 0]
    return float(np.arctan2(x_axis[1], x_axis[0]))


class InfoBuilder:
    def __init__(self, nusc, dataroot, max_sweeps, devkit):
        self.nusc, self.dataroot, self.max_sweeps = nusc, Path(dataroot), int(max_sweeps)
        _, self.transform_matrix, _, self.Quaternion = devkit

    def _pose(self, record, inverse):
        return self.transform_matrix(record["translation"], self.Quaternion(record["rotation"]), inverse=inverse)

    def sample_info(self, sample, with_annos):
        nusc = self.nusc
        ref_sd = nusc.get("sample_data", sample["data"][LIDAR])
        ref_cs = nusc.get("calibrated_sensor", ref_sd["calibrated_sensor_token"])
        ref_pose = nusc.get("ego_pose", ref_sd["ego_pose_token"])
        ref_time = 1e-6 * ref_sd["timestamp"]
        ref_from_car = self._pose(ref_cs, inverse=True)
        car_from_global = self._pose(ref_pose, inverse=True)
        lidar_path = _relative(nusc.get_sample_data_path(ref_sd["token"]), self.dataroot)

        cam_path, cam_intrinsic = None, None
        if CAMERA in sample["data"]:
            cam_sd = nusc.get("sample_data", sample["data"][CAMERA])
            cam_cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
            cam_path = _relative(nusc.get_sample_data_path(cam_sd["token"]), self.dataroot)
            cam_intrinsic = np.array(cam_cs["camera_intrinsic"])

        info = {"lidar_path": lidar_path, "cam_front_path": cam_path, "cam_intrinsic": cam_intrinsic,
                "token": sample["token"], "sweeps": self.sweeps(ref_sd, ref_from_car, car_from_global, ref_time),
                "ref_from_car": ref_from_car, "car_from_global": car_from_global, "timestamp": ref_time}
        if with_annos:
            info.update(self.annotations(sample, ref_sd, ref_cs, ref_pose))
        return info

    def sweeps(self, ref_sd, ref_from_car, car_from_global, ref_time):
        nusc, sweeps, current = self.nusc, [], ref_sd
        while len(sweeps) < self.max_sweeps - 1:
            if current["prev"] == "":
                if sweeps:
                    sweeps.append(sweeps[-1])
                else:
                    sweeps.append({"lidar_path": _relative(nusc.get_sample_data_path(current["token"]), self.dataroot),
                                   "sample_data_token": current["token"], "transform_matrix": None,
                                   "time_lag": 0.0})
                continue
            current = nusc.get("sample_data", current["prev"])
            global_from_car = self._pose(nusc.get("ego_pose", current["ego_pose_token"]), inverse=False)
            car_from_current = self._pose(nusc.get("calibrated_sensor", current["calibrated_sensor_token"]),
                                          inverse=False)
            sweeps.append({
                "lidar_path": _relative(nusc.get_sample_data_path(current["token"]), self.dataroot),
                "sample_data_token": current["token"],
                "transform_matrix": reduce(np.dot, [ref_from_car, car_from_global, global_from_car, car_from_current]),
                "global_from_car": global_from_car,
                "car_from_current": car_from_current,
                "time_lag": ref_time - 1e-6 * current["timestamp"],
            })
        return sweeps

    def annotations(self, sample, ref_sd, ref_cs, ref_pose):
        nusc = self.nusc
        _, boxes, _ = nusc.get_sample_data(ref_sd["token"])  # in the key frame's lidar frame
        records = [nusc.get("sample_annotation", box.token) for box in boxes]
        # Velocities are estimated in the global frame; rotate them into the lidar frame.
        global_to_lidar = (self.Quaternion(ref_cs["rotation"]).rotation_matrix.T
                           @ self.Quaternion(ref_pose["rotation"]).rotation_matrix.T)
        velocity = np.array([global_to_lidar @ nusc.box_velocity(box.token) for box in boxes]).reshape(-1, 3)
        locs = np.array([box.center for box in boxes]).reshape(-1, 3)
        dims = np.array([box.wlh for box in boxes]).reshape(-1, 3)[:, [1, 0, 2]]  # wlh -> lwh (dx, dy, dz)
        yaws = np.array([yaw_of(box.orientation) for box in boxes]).reshape(-1, 1)
        num_lidar = np.array([r["num_lidar_pts"] for r in records], dtype=np.int64)
        num_radar = np.array([r["num_radar_pts"] for r in records], dtype=np.int64)
        names = np.array([DETECTION_NAMES.get(box.name, "ignore") for box in boxes], dtype="<U32")
        tokens = np.array([box.token for box in boxes], dtype="<U32")
        keep = (num_lidar + num_radar) > 0
        gt_boxes = np.concatenate([locs, dims, yaws, velocity[:, :2]], axis=1)
        return {"gt_boxes": gt_boxes[keep], "gt_boxes_velocity": velocity[keep], "gt_names": names[keep],
                "gt_boxes_token": tokens[keep], "num_lidar_pts": num_lidar[keep], "num_radar_pts": num_radar[keep]}


def _dump(obj, path):
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(obj, f)
    os.replace(tmp, path)


def _names(names, limit=5):
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def official_home(name, scene_splits, version):
    """'v1.0-trainval's train split' for a scene name, from the splits of the other releases; None if in none."""
    homes = [f"{other}'s {devkit_split} split" for other, splits in VERSION_SPLITS.items() if other != version
             for devkit_split in splits.values() if name in scene_splits.get(devkit_split, ())]
    return " and ".join(homes) or None


def scenes_outside_the_splits(on_disk, scene_splits, version, max_sweeps):
    """The message when no scene on disk is in `version`'s splits: the scenes, where they belong, the fixes."""
    wanted = ", ".join(VERSION_SPLITS[version].values())
    described = [f"{name} ({official_home(name, scene_splits, version) or 'in no official split'})"
                 for name in on_disk]
    homes = {official_home(n, scene_splits, version) for n in on_disk} - {None}
    versions = sorted({h.split("'s ")[0] for h in homes})
    relayout = (f"lay them out as {' or '.join(versions)} (tables in ROOT/VERSION/VERSION/*.json) and pass --version "
                f"{versions[0]}, or " if versions else "")
    return (f"none of the {len(on_disk)} scene(s) on disk is in {version}'s splits ({wanted}): "
            f"{_names(described)}; {relayout}pass --split all to write every scene on disk to "
            f"{info_file_name(max_sweeps, ALL_SPLIT)} for pre-training (it reads no labels)")


def _check_build_args(version, split, max_sweeps):
    if version not in VERSION_SPLITS:
        raise ValueError(f"--version {version!r}: use one of {sorted(VERSION_SPLITS)}")
    if split not in SPLIT_CHOICES:
        raise ValueError(f"--split {split!r}: use one of {list(SPLIT_CHOICES)}")
    if max_sweeps < 1:
        raise ValueError(f"--max_sweeps {max_sweeps}: at least 1")


def _scene_splits(nusc, version, split, create_splits_scenes, dataroot, max_sweeps):
    """(scene token -> split name, scenes without lidar files, scenes on disk outside the release's splits)."""
    scene_splits = create_splits_scenes()
    split_of_scene = {}
    for name_split, devkit_split in VERSION_SPLITS[version].items():
        for name in scene_splits[devkit_split]:
            split_of_scene[name] = name_split

    unavailable, on_disk, outside, scene_split = [], [], [], {}
    for scene in nusc.scene:
        first = nusc.get("sample", scene["first_sample_token"])
        if not Path(nusc.get_sample_data_path(first["data"][LIDAR])).is_file():
            unavailable.append(scene["name"])
            continue
        on_disk.append(scene["name"])
        if split == ALL_SPLIT:
            scene_split[scene["token"]] = ALL_SPLIT
        elif scene["name"] in split_of_scene:
            scene_split[scene["token"]] = split_of_scene[scene["name"]]
        else:
            outside.append(scene["name"])
    if not on_disk:
        raise ValueError(f"none of the {len(unavailable)} scene(s) of {version} has its lidar files under {dataroot} "
                         f"(e.g. {_names(unavailable, 3)}): expected samples/LIDAR_TOP/*.pcd.bin there")
    if not scene_split:
        raise ValueError(scenes_outside_the_splits(on_disk, scene_splits, version, max_sweeps))
    return scene_split, unavailable, outside


def _split_infos(nusc, builder, scene_split, splits, with_annos, labelled, verbose):
    """(split name -> infos of its key frames with a lidar file, number of key frames without one)."""
    infos = {name_split: [] for name_split in splits}
    missing_key_frames = 0
    samples = nusc.sample
    try:
        from tqdm import tqdm
        samples = tqdm(samples, desc="nuScenes infos", unit="sample", disable=not verbose)
    except ImportError:
        pass
    for sample in samples:
        sample_split = scene_split.get(sample["scene_token"])
        if sample_split is None:
            continue
        if not Path(nusc.get_sample_data_path(sample["data"][LIDAR])).is_file():
            missing_key_frames += 1
            continue
        infos[sample_split].append(builder.sample_info(sample, with_annos=with_annos and labelled
                                                       and sample_split != "test"))
    return infos, missing_key_frames


def _log_summary(log, summary, root):
    dataroot, version = summary["dataroot"], summary["version"]
    unavailable, outside = summary["scenes_without_lidar"], summary["scenes_outside_the_splits"]
    frames = ", ".join(f"{split} {n}" for split, n in summary["frames"].items())
    log(f"nuScenes {version}: {frames} frames -> {dataroot}")
    if unavailable:
        log(f"  {len(unavailable)} scene(s) skipped, their first lidar file is missing: {unavailable[:5]}")
    if outside:
        log(f"  {len(outside)} scene(s) on disk are in none of {version}'s splits and were left out: "
            f"{_names(outside)}; --split all takes every scene on disk")
    if summary["missing_key_frames"]:
        log(f"  {summary['missing_key_frames']} key frame(s) skipped, lidar file missing")
    if summary["missing_sweep_files"]:
        log(f"  {summary['missing_sweep_files']} of {summary['sweep_files']} sweep files listed are missing; the "
            "reader skips them")
    if Path(dataroot) == Path(root):
        log(f"  note: the reader opens DATA_PATH/VERSION; link it here: mkdir -p data/nuscenes && "
            f"ln -s {Path(root).resolve()} data/nuscenes/{version}")


def build_nuscenes_infos(root, version="v1.0-trainval", max_sweeps=10, with_annos=True, verbose=True, log=print,
                         split="official"):
    """Write the info files; returns a summary dict (frames per split, skipped scenes and frames, sweep files).

    split: "official" (the release's splits, one file each) or "all" (every scene on disk in one file,
    nuscenes_infos_<S>sweeps_all.pkl, whatever the splits say). With "official", a dataset none of whose scenes on
    disk is in the release's splits raises ValueError (naming them and the release they belong to) before anything
    is written."""
    _check_build_args(version, split, max_sweeps)
    devkit = _devkit()
    NuScenes, _, create_splits_scenes, _ = devkit
    dataroot = resolve_dataroot(root, version)
    start = time.time()
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=verbose)
    scene_split, unavailable, outside = _scene_splits(nusc, version, split, create_splits_scenes, dataroot,
                                                      max_sweeps)
    builder = InfoBuilder(nusc, dataroot, max_sweeps, devkit)
    splits = [ALL_SPLIT] if split == ALL_SPLIT else list(VERSION_SPLITS[version])
    infos, missing_key_frames = _split_infos(nusc, builder, scene_split, splits, with_annos,
                                             version != "v1.0-test", verbose)

    written = {}
    for name_split, split_infos in infos.items():
        path = dataroot / info_file_name(max_sweeps, name_split)
        _dump(split_infos, path)
        written[name_split] = str(path)
    sweep_paths = {s["lidar_path"] for split_infos in infos.values() for info in split_infos for s in info["sweeps"]
                   if s["transform_matrix"] is not None}
    missing_sweeps = sum(not (dataroot / p).is_file() for p in sweep_paths)
    summary = {"dataroot": str(dataroot), "version": version, "max_sweeps": max_sweeps,
               "frames": {split: len(v) for split, v in infos.items()}, "files": written,
               "scenes_without_lidar": unavailable, "scenes_outside_the_splits": outside,
               "missing_key_frames": missing_key_frames,
               "sweep_files": len(sweep_paths), "missing_sweep_files": missing_sweeps,
               "seconds": round(time.time() - start, 1)}
    if log is not None:
        _log_summary(log, summary, root)
    return summary
