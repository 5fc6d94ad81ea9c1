"""The same (seed, epoch) gives the same masks and targets whoever serves a sample: one process (workers 0) is
the reference, against 2 persistent workers over 2 epochs and against the union of two ranks' shards. And the
mask is uniform: over many seeds each non-empty cell of a fixed frame is masked MASK_RATIO of the time, within
the binomial spread."""
import numpy as np
import pytest

from conftest import TINY_RANGE, make_tiny_cfg
from pcdet_bevmae.config import cfg_from_yaml_file
from pcdet_bevmae.datasets import build_dataloader
from pcdet_bevmae.demo import write_folder
from pcdet_bevmae.processor.bev_masking import MASK_OUTPUT_KEYS, draw_bev_mask, num_cells_to_mask
from pcdet_bevmae.processor.sample_rng import RNG_KEY, STREAM_MASK, sample_rng
from test_faults import CFG, REPO

NUM_SCANS = 6
EPOCHS = 2
SEED = 666


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scans")
    write_folder(folder, num_frames=NUM_SCANS, seed=9, fmt="bin", num_beams=16, azimuth_steps=256, progress=False)
    return folder


def folder_cfg(scans):
    cfg = cfg_from_yaml_file(CFG)
    data = cfg.DATA_CONFIG
    data.DATASET, data.DATA_PATH, data.SAMPLED_INTERVAL = "FolderDataset", str(scans), {"train": 1, "test": 1}
    data.POINT_CLOUD_RANGE = [-12.8, -12.8, -2, 12.8, 12.8, 4]
    return cfg


def served(cfg, workers=0, rank=0, world_size=1):
    """[{frame_id: {key: array}} per epoch] of one rank's loader (batch 1, augmentation on, shuffled)."""
    _, loader, sampler = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, workers=workers,
                                          training=True, seed=SEED, root_dir=REPO, rank=rank, world_size=world_size)
    assert loader.persistent_workers == (workers > 0)
    epochs = []
    for epoch in range(EPOCHS):
        sampler.set_epoch(epoch)
        epochs.append({b["frame_id"][0]: {k: b[k] for k in (*MASK_OUTPUT_KEYS, "voxel_coords", "points")}
                       for b in loader})
    return epochs


@pytest.fixture(scope="module")
def reference(scans):
    epochs = served(folder_cfg(scans))
    assert all(len(e) == NUM_SCANS for e in epochs)
    assert any(not np.array_equal(epochs[0][f]["bev_mask_cells"], epochs[1][f]["bev_mask_cells"]) for f in epochs[0])
    return epochs


def assert_same(got, want):
    assert sorted(got) == sorted(want)
    for frame_id, sample in want.items():
        for key, value in sample.items():
            np.testing.assert_array_equal(got[frame_id][key], value, err_msg=f"{frame_id} {key}")


def test_two_persistent_workers_over_two_epochs(scans, reference, one_thread):
    for got, want in zip(served(folder_cfg(scans), workers=2), reference):
        assert_same(got, want)


def test_the_union_of_two_ranks_shards(scans, reference, one_thread):
    shards = [served(folder_cfg(scans), rank=rank, world_size=2) for rank in range(2)]
    for epoch, want in enumerate(reference):
        assert not set(shards[0][epoch]) & set(shards[1][epoch])
        assert_same({**shards[0][epoch], **shards[1][epoch]}, want)


# ------------------------------------------------------------------------------------------ uniform masking

RATIO = 0.7
DRAWS = 2000
Z = 5.0  # per cell; with ~40 cells a fair draw leaves the band with probability ~2e-5


def fixed_frame(processor_for):
    cfg = make_tiny_cfg(ratio=RATIO)
    proc = processor_for(cfg)
    rng = np.random.default_rng(1)
    points = np.c_[rng.uniform(TINY_RANGE[0], TINY_RANGE[3], (300, 2)), rng.uniform(-1.5, 3.5, 300),
                   rng.uniform(0, 1, (300, 2))].astype(np.float32)
    points = points[(points[:, 0] // 0.8 + points[:, 1] // 0.8) % 5 != 0]  # some cells stay empty
    data = proc.forward({"points": points, "use_lead_xyz": True, RNG_KEY: (0, 0, 0)})
    return data, proc, cfg


def fair_draw(data, proc, seed):
    out = draw_bev_mask(data["voxel_coords"], data["voxel_num_points"], data["points"],
                        sample_rng({RNG_KEY: (seed, 0, 0)}, STREAM_MASK), RATIO, 8, proc.voxel_size,
                        proc.point_cloud_range)
    return out["bev_mask_cells"]


def biased_draw(data, proc, seed):
    """Cells of higher index are drawn more often (weights 1 .. n): the count is right, the choice is not."""
    cells = np.unique(data["voxel_coords"][:, 1:] // 8, axis=0)
    weights = np.arange(1, len(cells) + 1, dtype=float)
    pick = np.random.default_rng(seed).choice(len(cells), num_cells_to_mask(len(cells), RATIO), replace=False,
                                              p=weights / weights.sum())
    return cells[pick]


def within_binomial_band(draw, data, proc):
    cells = [tuple(c) for c in np.unique(data["voxel_coords"][:, 1:] // 8, axis=0)]
    p = num_cells_to_mask(len(cells), RATIO) / len(cells)
    counts = dict.fromkeys(cells, 0)
    for seed in range(DRAWS):
        for cell in draw(data, proc, seed):
            counts[tuple(cell)] += 1
    band = Z * np.sqrt(DRAWS * p * (1 - p))
    return len(cells), max(abs(c - DRAWS * p) for c in counts.values()) <= band


def test_every_non_empty_cell_is_masked_at_the_ratio(processor_for):
    data, proc, _ = fixed_frame(processor_for)
    num_cells, fair = within_binomial_band(fair_draw, data, proc)
    assert 20 <= num_cells < 64 and fair
    assert not within_binomial_band(biased_draw, data, proc)[1]  # the bound does catch a biased draw
