"""A stock-style OpenPCDet dataset (a DatasetTemplate subclass, as a user writes one for their own data) gives
identical batches with and without `import pcdet_bevmae`: every key, dtype and value, same seeds. The bridge
wraps DatasetTemplate.__init__ / prepare_data / collate_batch (openpcdet/bridge.py's docstring says why); a
non-BEV-MAE config must take OpenPCDet's own code paths through all three.

Each run is a fresh interpreter, so the patching happens only in the one that imports the plugin. Run by
`make test-openpcdet` (see tests/openpcdet_site/openpcdet_env.py for where `pcdet` comes from).
"""
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pcdet")

from pcdet_bevmae.openpcdet import bridge as openpcdet  # noqa: E402

if not openpcdet.available():
    pytest.skip(f"OpenPCDet is installed but not usable: {openpcdet.unavailable_reason()}", allow_module_level=True)

HAND_MADE_BATCHES = r'''
import pickle, sys
from pathlib import Path

import numpy as np
import torch
from easydict import EasyDict

out, with_plugin = sys.argv[1], sys.argv[2] == "1"
if with_plugin:
    import pcdet_bevmae  # noqa: F401
from pcdet.datasets.dataset import DatasetTemplate

CFG = EasyDict({
    "DATA_PATH": ".",
    "POINT_CLOUD_RANGE": [-9.6, -9.6, -2.0, 9.6, 9.6, 4.0],
    "DATA_AUGMENTOR": {"DISABLE_AUG_LIST": ["placeholder"], "AUG_CONFIG_LIST": [
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"]},
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.78539816, 0.78539816]},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05]}]},
    "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding",
                               "used_feature_list": ["x", "y", "z", "intensity"],
                               "src_feature_list": ["x", "y", "z", "intensity"]},
    "DATA_PROCESSOR": [
        {"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
        {"NAME": "shuffle_points", "SHUFFLE_ENABLED": {"train": True, "test": False}},
        {"NAME": "transform_points_to_voxels", "VOXEL_SIZE": [0.1, 0.1, 0.15], "MAX_POINTS_PER_VOXEL": 5,
         "MAX_NUMBER_OF_VOXELS": {"train": 20000, "test": 20000}}],
})


class HandMade(DatasetTemplate):
    """Four frames in memory: points, boxes of two classes; frame 2 holds only a class not trained on (so the
    stock pipeline re-samples it) and frame 3 a box partly outside the range."""

    def __init__(self, dataset_cfg, class_names, training=True, logger=None):
        super().__init__(dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                         root_path=Path("."), logger=logger)
        rng = np.random.default_rng(11)
        self.frames = []
        for i in range(4):
            points = np.concatenate([rng.uniform([-9, -9, -1.5], [9, 9, 3.5], (400 + 25 * i, 3)),
                                     rng.uniform(0, 1, (400 + 25 * i, 1))], axis=1).astype(np.float32)
            centres = rng.uniform([-6, -6, 0], [6, 6, 1], (3, 3))
            boxes = np.concatenate([centres, np.tile([[4.0, 1.8, 1.6]], (3, 1)), rng.uniform(-3, 3, (3, 1))],
                                   axis=1).astype(np.float32)
            names = np.array(["Pedestrian"] * 3 if i == 2 else ["Vehicle", "Pedestrian", "Vehicle"])
            if i == 3:
                boxes[0, :2] = [9.5, 9.5]
            self.frames.append((points, boxes, names))

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, index):
        points, boxes, names = self.frames[index]
        return self.prepare_data(data_dict={"points": points.copy(), "frame_id": f"{index:03d}",
                                            "gt_boxes": boxes.copy(), "gt_names": names.copy()})


np.random.seed(7)
torch.manual_seed(7)
dataset = HandMade(CFG, ["Vehicle"], training=True)
loader = torch.utils.data.DataLoader(dataset, batch_size=2, shuffle=True, num_workers=0,
                                     collate_fn=dataset.collate_batch)
batches = [batch for _ in range(2) for batch in loader]
patched = [getattr(DatasetTemplate, name).__module__ == "pcdet_bevmae.openpcdet.bridge"
           for name in ("__init__", "prepare_data", "collate_batch")]
with open(out, "wb") as f:
    pickle.dump({"patched": patched, "label_free": "_bevmae_label_free" in dataset.__dict__,
                 "batches": batches}, f)
'''


def _batches(tmp_path, with_plugin):
    script = tmp_path / "hand_made_batches.py"
    script.write_text(HAND_MADE_BATCHES)
    out = tmp_path / f"batches_{int(with_plugin)}.pkl"
    run = subprocess.run([sys.executable, str(script), str(out), str(int(with_plugin))], capture_output=True,
                         text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    with open(out, "rb") as f:
        return pickle.load(f)


def _differences(a, b, where):
    """Where `b` differs from `a` (type, dtype, shape or value), as readable lines."""
    if type(a) is not type(b):
        return [f"{where}: {type(a).__name__} vs {type(b).__name__}"]
    if isinstance(a, np.ndarray):
        if a.dtype != b.dtype or a.shape != b.shape:
            return [f"{where}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"]
        same = np.array_equal(a, b, equal_nan=a.dtype.kind == "f") if a.dtype != object else all(
            not _differences(x, y, where) for x, y in zip(a.ravel(), b.ravel()))
        return [] if same else [f"{where}: values differ"]
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return [f"{where}: keys {sorted(a.keys() ^ b.keys())} in one only"]
        return [line for k in a for line in _differences(a[k], b[k], f"{where}[{k!r}]")]
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} vs {len(b)}"]
        return [line for i, (x, y) in enumerate(zip(a, b)) for line in _differences(x, y, f"{where}[{i}]")]
    return [] if a == b else [f"{where}: {a!r} vs {b!r}"]


def test_a_stock_datasets_batches_are_identical_with_and_without_the_plugin(tmp_path):
    without = _batches(tmp_path, with_plugin=False)
    with_ = _batches(tmp_path, with_plugin=True)
    assert without["patched"] == [False] * 3 and with_["patched"] == [True] * 3  # the wrappers are in the way
    assert not without["label_free"] and not with_["label_free"]
    batches = without["batches"]
    assert len(batches) == 4
    for batch in batches:
        assert batch["batch_size"] == 2 and batch["voxels"].shape[0] > 300 and batch["voxels"].dtype == np.float32
        assert batch["gt_boxes"].shape[-1] == 8 and (batch["gt_boxes"][..., 7] <= 1).all()  # Vehicle boxes only
        assert not any(key.startswith("bev_mask") for key in batch)
    assert "002" not in [f for batch in batches for f in batch["frame_id"]]  # no Vehicle: re-sampled, as stock
    differ = _differences(without["batches"], with_["batches"], "batches")
    assert not differ, "batches that differ once pcdet_bevmae is imported:\n" + "\n".join(differ)
