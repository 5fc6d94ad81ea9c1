"""Masks under OpenPCDet's own build_dataloader (no fixed seed, 2 forked workers): the bridge hands the masking
steps the sample's identity (DATA_CONFIG.SEED, epoch, index), so each sample's mask is the one its own stream
draws, whichever worker serves it, repeats under the seed and changes with the epoch. For the BEV step the
reference is the mask drawn from the sample's own voxels with the stream seeded by (seed, epoch, index, mask);
for the voxel step of the VoxelMAE baseline, a one-process run (workers 0)."""
import logging

import numpy as np
import pytest
import torch

pytest.importorskip("pcdet")

from pcdet_bevmae.openpcdet import bridge as openpcdet  # noqa: E402
from pcdet_bevmae.openpcdet import sample_identity  # noqa: E402

if not openpcdet.available():
    pytest.skip(f"OpenPCDet is installed but not usable: {openpcdet.unavailable_reason()}", allow_module_level=True)

from pcdet.datasets import build_dataloader  # noqa: E402
from pcdet.datasets.processor.data_processor import DataProcessor  # noqa: E402

from pcdet_bevmae.demo import write_waymo_processed  # noqa: E402
from pcdet_bevmae.processor.bev_masking import draw_bev_mask  # noqa: E402
from pcdet_bevmae.processor.sample_rng import STREAM_MASK  # noqa: E402
from pcdet_bevmae.processor.voxel_masking import voxel_mae_masking  # noqa: E402
from test_openpcdet_bridge import REPO, TINY_RANGE, opc_cfg  # noqa: E402

CONFIGS = {"bev": "cfgs/waymo/bevmae_pretrain.yaml", "voxel": "cfgs/waymo/ablations/masking_voxel.yaml"}
MASK_KEY = {"bev": "bev_mask_cells", "voxel": "voxel_mask_coords"}
EPOCHS = 2


@pytest.fixture(scope="module")
def waymo_scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo_masks")
    write_waymo_processed(root, num_sequences=2, frames_per_sequence=3, seed=3, with_annos=False, num_beams=16,
                          azimuth_steps=256, progress=False)
    return root


def shipped_cfg(kind, root):
    """The shipped config on a tiny range, OpenPCDet's augmentation and point shuffle as they are."""
    return opc_cfg(CONFIGS[kind], REPO, ["DATA_CONFIG.DATA_PATH", str(root), "DATA_CONFIG.POINT_CLOUD_RANGE",
                                         TINY_RANGE, "DATA_CONFIG.SAMPLED_INTERVAL", "train:1,test:1"])


def masking_cfg(kind, root):
    """shipped_cfg without OpenPCDet's augmentation and point shuffle, so that a sample's voxels are the scan's
    own and the reference mask can be drawn from them by hand."""
    cfg = shipped_cfg(kind, root)
    cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    for step in cfg.DATA_CONFIG.DATA_PROCESSOR:
        if step.NAME == "shuffle_points":
            step.SHUFFLE_ENABLED = {"train": False, "test": False}
    return cfg


def masks_per_epoch(cfg, kind, workers, start_method=None, tell_epoch=True):
    """[{frame_id: (mask, batch)}] per epoch, from OpenPCDet's loader (batch 1, shuffled, seed None); without
    tell_epoch the epochs run as OpenPCDet's train_model runs them: a new iterator each, no epoch given."""
    dataset, loader, sampler = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False,
                                                workers=workers, training=True,
                                                logger=logging.getLogger("bridge.masks"))
    assert sampler is None and dataset._bevmae_label_free
    if start_method is not None:  # spawn: as under OpenPCDet's init_dist_pytorch
        loader.multiprocessing_context = start_method
    epochs = []
    for epoch in range(EPOCHS):
        if tell_epoch:
            sample_identity.set_epoch(dataset, epoch)
        epochs.append({batch["frame_id"][0]: (batch[MASK_KEY[kind]], batch) for batch in loader})
    return dataset, epochs


def test_the_voxel_masking_step_is_registered_in_openpcdet():
    assert DataProcessor.voxel_mae_masking is voxel_mae_masking


def assert_masks_follow_the_streams(cfg, dataset, epochs):
    """Each sample's BEV mask is the one drawn from its own voxels by the stream (seed 0, epoch, index, mask)."""
    step = next(s for s in cfg.DATA_CONFIG.DATA_PROCESSOR if s.NAME == "bev_mae_masking")
    index_of = {info["frame_id"]: i for i, info in enumerate(dataset.infos)}
    for epoch, masks in enumerate(epochs):
        assert sorted(masks) == sorted(index_of)
        for frame_id, (cells, batch) in masks.items():
            rng = np.random.default_rng([0, epoch, index_of[frame_id], STREAM_MASK])
            want = draw_bev_mask(batch["voxel_coords"][:, 1:], batch["voxel_num_points"], batch["points"][:, 1:],
                                 rng, float(step.MASK_RATIO), int(step.BEV_STRIDE), dataset.voxel_size,
                                 dataset.point_cloud_range)
            np.testing.assert_array_equal(cells[:, 1:], want["bev_mask_cells"], err_msg=f"{frame_id} {epoch}")
    assert any(not np.array_equal(epochs[0][f][0], epochs[1][f][0]) for f in epochs[0])


def test_bev_masks_follow_each_samples_stream_whoever_serves_it(waymo_scans):
    cfg = masking_cfg("bev", waymo_scans)
    dataset, epochs = masks_per_epoch(cfg, "bev", workers=2)
    assert_masks_follow_the_streams(cfg, dataset, epochs)


@pytest.mark.parametrize("workers", [0, 2])
def test_epochs_nobody_names_are_counted_from_the_samples_served(waymo_scans, workers):
    """OpenPCDet's train_model: a new iterator an epoch, no set_epoch. Epoch 2 draws epoch 2's masks, not 0's."""
    cfg = masking_cfg("bev", waymo_scans)
    dataset, epochs = masks_per_epoch(cfg, "bev", workers=workers, tell_epoch=False)
    assert_masks_follow_the_streams(cfg, dataset, epochs)


def test_counted_epochs_per_rank_under_a_padded_distributed_sampler(waymo_scans):
    """Two ranks over three frames: OpenPCDet's DistributedSampler serves each rank ceil(3 / 2) = 2 samples an
    epoch (one a padded repeat). Each rank (its own dataset, as in its own process) counts its epochs; every
    sample a rank serves carries the mask of its (seed, epoch, index) stream, the padded repeats included."""
    cfg = masking_cfg("bev", waymo_scans)
    ranks = 2
    served = [[] for _ in range(EPOCHS)]
    for rank in range(ranks):
        dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                         training=True, logger=logging.getLogger("bridge.masks"))
        assert len(dataset) == 3
        dataset.__dict__[sample_identity.ATTR].world_size = ranks  # as attach() finds it under 2 ranks
        sampler = torch.utils.data.distributed.DistributedSampler(dataset, num_replicas=ranks, rank=rank)
        loader = torch.utils.data.DataLoader(dataset, batch_size=1, sampler=sampler, collate_fn=dataset.collate_batch)
        for epoch in range(EPOCHS):
            sampler.set_epoch(epoch)  # train_model's call: it orders the frames, it tells the dataset nothing
            served[epoch] += [(batch["frame_id"][0], batch) for batch in loader]
    _, reference = masks_per_epoch(cfg, "bev", workers=0)
    for epoch in range(EPOCHS):
        assert len(served[epoch]) == 4 and {f for f, _ in served[epoch]} == set(reference[epoch])
        for frame_id, batch in served[epoch]:
            np.testing.assert_array_equal(batch["bev_mask_cells"], reference[epoch][frame_id][0],
                                          err_msg=f"{frame_id} {epoch}")


def test_openpcdet_augmentation_follows_the_sample_whoever_serves_it(waymo_scans):
    """OpenPCDet's flip / rotation / scaling and point shuffle draw from numpy's global state, seeded from the
    sample's stream while it is served: 2 workers serve the points and masks of 1 process, a rerun repeats
    them, the next epoch augments anew, and numpy's state outside the dataset is left as it was."""
    cfg = shipped_cfg("bev", waymo_scans)
    assert {a.NAME for a in cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST} >= {"random_world_rotation"}
    np.random.seed(5)
    outside = np.random.get_state()[1].copy()
    _, one = masks_per_epoch(cfg, "bev", workers=0)
    assert np.array_equal(np.random.get_state()[1], outside)
    _, two = masks_per_epoch(cfg, "bev", workers=2)
    _, again = masks_per_epoch(cfg, "bev", workers=0)
    for epoch in range(EPOCHS):
        for frame_id, (cells, batch) in one[epoch].items():
            for other in (two, again):
                np.testing.assert_array_equal(other[epoch][frame_id][1]["points"], batch["points"])
                np.testing.assert_array_equal(other[epoch][frame_id][0], cells, err_msg=f"{frame_id} {epoch}")
    assert all(not np.array_equal(one[0][f][1]["points"], one[1][f][1]["points"]) for f in one[0])


def test_merged_epochs_take_the_epoch_from_the_index(waymo_scans):
    """OpenPCDet's merge_all_iters_to_one_epoch: one long epoch whose index // frames is the epoch."""
    cfg = masking_cfg("bev", waymo_scans)
    _, reference = masks_per_epoch(cfg, "bev", workers=0)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                          training=True, logger=logging.getLogger("bridge.masks"),
                                          merge_all_iters_to_one_epoch=True, total_epochs=EPOCHS)
    frames = len(dataset.infos)
    assert len(dataset) == EPOCHS * frames
    for index in (0, frames - 1, frames, 2 * frames - 1):
        sample = loader.collate_fn([dataset[index]])
        want = reference[index // frames][sample["frame_id"][0]][0]
        np.testing.assert_array_equal(sample["bev_mask_cells"], want, err_msg=str(index))


@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_voxel_masks_with_two_workers_equal_one_process_and_repeat(waymo_scans, start_method):
    """Spawn-started workers unpickle the dataset in a fresh interpreter: the identity comes along."""
    cfg = masking_cfg("voxel", waymo_scans)
    _, reference = masks_per_epoch(cfg, "voxel", workers=0)
    _, served = masks_per_epoch(cfg, "voxel", workers=2, start_method=start_method)
    for epoch in range(EPOCHS):
        assert sorted(served[epoch]) == sorted(reference[epoch])
        for frame_id, (coords, _) in reference[epoch].items():
            assert len(coords) > 0
            np.testing.assert_array_equal(served[epoch][frame_id][0], coords, err_msg=f"{frame_id} {epoch}")
    assert any(not np.array_equal(reference[0][f][0], reference[1][f][0]) for f in reference[0])


def test_another_seed_gives_other_masks(waymo_scans):
    cfg = masking_cfg("voxel", waymo_scans)
    _, base = masks_per_epoch(cfg, "voxel", workers=0)
    cfg.DATA_CONFIG.SEED = 1
    _, other = masks_per_epoch(cfg, "voxel", workers=0)
    assert any(not np.array_equal(base[0][f][0], other[0][f][0]) for f in base[0])
