"""BEV-guided masking: counts, flags, determinism, targets and collate, checked against brute-force loops.

Geometry: the tiny range [0,0,-2, 6.4,6.4,4] with 0.1 x 0.1 x 0.15 m voxels, i.e. 64 x 64 x 40 voxels and
8 x 8 BEV cells of 0.8 m (stride 8).
"""
import math
from collections import Counter, defaultdict
from fractions import Fraction

import numpy as np
import pytest

from conftest import TINY_RANGE
from pcdet_bevmae.datasets.dataset import collate_batch
from pcdet_bevmae.processor.bev_masking import draw_bev_mask

VOXEL = [0.1, 0.1, 0.15]
STRIDE = 8
CELLS_PER_SIDE = 8


def expected_mask_count(ratio, k):
    """round-half-up(ratio * k) in exact decimal arithmetic, clipped to [1, k-1]; 0 when k < 2."""
    if k < 2:
        return 0
    n = math.floor(Fraction(str(ratio)) * k + Fraction(1, 2))
    return min(max(n, 1), k - 1)


def points_in_voxels(rng, voxels, per_voxel=(1, 4), features=2):
    """Points strictly inside the given (ix, iy, iz) voxels (at least 5% of a voxel from every face), so their
    voxel is unambiguous in any precision. Extra feature columns are random."""
    out = []
    for ix, iy, iz in voxels:
        n = int(rng.integers(per_voxel[0], per_voxel[1] + 1))
        frac = rng.uniform(0.05, 0.95, size=(n, 3))
        xyz = np.array(TINY_RANGE[:3]) + (np.array([ix, iy, iz]) + frac) * np.array(VOXEL)
        out.append(np.concatenate([xyz, rng.uniform(0, 1, size=(n, features))], axis=1))
    return np.concatenate(out).astype(np.float32)


def random_voxels_in_cells(rng, cells, voxels_per_cell=(1, 5)):
    voxels = set()
    for cy, cx in cells:
        for _ in range(int(rng.integers(voxels_per_cell[0], voxels_per_cell[1] + 1))):
            voxels.add((cx * STRIDE + int(rng.integers(STRIDE)), cy * STRIDE + int(rng.integers(STRIDE)),
                        int(rng.integers(40))))
    return sorted(voxels)


def random_cells(rng, k):
    flat = rng.choice(CELLS_PER_SIDE * CELLS_PER_SIDE, size=k, replace=False)
    return [(int(f) // CELLS_PER_SIDE, int(f) % CELLS_PER_SIDE) for f in flat]


def brute_voxel(p):
    """(ix, iy, iz) of an in-range point by plain float64 arithmetic, or None."""
    idx = tuple(int(math.floor((float(p[d]) - TINY_RANGE[d]) / VOXEL[d])) for d in range(3))
    grid = (64, 64, 40)
    return idx if all(0 <= idx[d] < grid[d] for d in range(3)) else None


def brute_cell(p):
    v = brute_voxel(p)
    return None if v is None else (v[1] // STRIDE, v[0] // STRIDE)  # (cell_y, cell_x)


def hand_voxelize(points, cap=5):
    """A python dict voxelizer: coords (z, y, x), capped counts, uncapped counts."""
    counts = Counter()
    for p in points:
        v = brute_voxel(p)
        if v is not None:
            counts[v] += 1
    keys = list(counts)
    coords = np.array([[iz, iy, ix] for ix, iy, iz in keys], dtype=np.int32).reshape(-1, 3)
    capped = np.array([min(counts[k], cap) for k in keys], dtype=np.int32)
    return coords, capped


def draw(points, seed=0, ratio=0.7, cap=5, **kwargs):
    coords, num = hand_voxelize(points, cap)
    out = draw_bev_mask(coords, num, points, np.random.default_rng(seed), ratio, STRIDE, VOXEL, TINY_RANGE, **kwargs)
    return coords, num, out


def cell_set(cells):
    return {(int(y), int(x)) for y, x in np.asarray(cells).reshape(-1, 2)}


# ---------------------------------------------------------------------------------------------- counts, flags

@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 10, 37, 64])
@pytest.mark.parametrize("ratio", [0.1, 0.25, 0.3, 0.35, 0.5, 0.7, 0.9, 0.999])
def test_mask_count_per_sample(ratio, k):
    rng = np.random.default_rng(1000 * k + int(ratio * 1000))
    cells = random_cells(rng, k)
    points = points_in_voxels(rng, random_voxels_in_cells(rng, cells))
    nonempty = {brute_cell(p) for p in points} - {None}
    assert nonempty == set(cells)                      # the hand-made frame is what it should be
    _, _, out = draw(points, seed=k, ratio=ratio)
    assert len(out["bev_mask_cells"]) == expected_mask_count(ratio, k)
    assert len(out["bev_mask_density"]) == expected_mask_count(ratio, k)


def test_expected_count_helper_rounds_half_up():
    # the rule itself, on the cases where halves occur: 0.5*3 = 1.5 -> 2, 0.5*5 = 2.5 -> 3, 0.7*5 = 3.5 -> 4,
    # 0.25*10 = 2.5 -> 3, 0.35*10 = 3.5 -> 4; and the clips
    assert [expected_mask_count(r, k) for r, k in [(0.5, 3), (0.5, 5), (0.7, 5), (0.25, 10), (0.35, 10)]] \
        == [2, 3, 4, 3, 4]
    assert expected_mask_count(0.1, 3) == 1 and expected_mask_count(0.999, 10) == 9
    assert expected_mask_count(0.7, 1) == 0 and expected_mask_count(0.7, 2) == 1


def test_mask_count_exact_decimal_halves_at_the_default_ratio():
    from pcdet_bevmae.processor.bev_masking import num_cells_to_mask

    rng = np.random.default_rng(45)
    cells = random_cells(rng, 45)
    points = points_in_voxels(rng, random_voxels_in_cells(rng, cells))
    _, _, out = draw(points, ratio=0.7)
    assert len(out["bev_mask_cells"]) == expected_mask_count(0.7, 45) == 32
    assert [num_cells_to_mask(n, 0.7) for n in (85, 165, 175)] == [60, 116, 123]


def test_masked_cells_nonempty_and_voxel_flags_by_brute_force():
    rng = np.random.default_rng(5)
    cells = random_cells(rng, 30)
    points = points_in_voxels(rng, random_voxels_in_cells(rng, cells, (1, 8)))
    coords, _, out = draw(points, seed=3, ratio=0.6)
    masked = cell_set(out["bev_mask_cells"])
    assert len(masked) == len(out["bev_mask_cells"]) == expected_mask_count(0.6, 30)  # no duplicates
    assert masked <= set(cells)
    flags = out["voxel_masked"]
    assert flags.dtype == bool and flags.shape == (len(coords),)
    for (iz, iy, ix), flag in zip(coords, flags):
        assert bool(flag) == ((iy // STRIDE, ix // STRIDE) in masked)
    cells_arr = out["bev_mask_cells"]
    keys = cells_arr[:, 0].astype(np.int64) * CELLS_PER_SIDE + cells_arr[:, 1]
    assert np.all(np.diff(keys) > 0)  # documented order: ascending cell_y * W + cell_x


def test_zero_and_one_nonempty_cell():
    rng = np.random.default_rng(0)
    points = points_in_voxels(rng, [(3, 4, 5), (5, 6, 7)])  # both in cell (0, 0)
    coords, _, out = draw(points, ratio=0.9)
    assert len(out["bev_mask_cells"]) == 0 and not out["voxel_masked"].any()
    assert out["bev_mask_points"].shape == (0, 3) and out["bev_mask_point_cell"].shape == (0,)
    empty = draw_bev_mask(np.zeros((0, 3), np.int32), np.zeros(0, np.int32), np.zeros((0, 5), np.float32),
                          np.random.default_rng(0), 0.7, STRIDE, VOXEL, TINY_RANGE)
    assert all(len(v) == 0 for v in empty.values())


def test_dataprocessor_mask_count_end_to_end(tiny_cfg, processor_for, process):
    for ratio in (0.3, 0.7):
        processor = processor_for(tiny_cfg(ratio=ratio, shuffle=True))
        for index, k in enumerate([1, 2, 7, 20, 64]):
            rng = np.random.default_rng(index)
            cells = random_cells(rng, k)
            points = points_in_voxels(rng, random_voxels_in_cells(rng, cells, (1, 6)), per_voxel=(1, 8))
            out = process(processor, points, key=(1, 0, index))
            voxel_cells = {(int(y) // STRIDE, int(x) // STRIDE) for _, y, x in out["voxel_coords"]}
            assert voxel_cells == set(cells)
            assert len(out["bev_mask_cells"]) == expected_mask_count(ratio, k)
            masked = cell_set(out["bev_mask_cells"])
            for (iz, iy, ix), flag in zip(out["voxel_coords"], out["voxel_masked"]):
                assert bool(flag) == ((iy // STRIDE, ix // STRIDE) in masked)


# ---------------------------------------------------------------------------------------------- determinism

def test_same_rng_seed_same_mask_different_seed_different_mask():
    rng = np.random.default_rng(9)
    points = points_in_voxels(rng, random_voxels_in_cells(rng, random_cells(rng, 40)))
    _, _, a = draw(points, seed=123, ratio=0.5)
    _, _, b = draw(points, seed=123, ratio=0.5)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    masks = {tuple(map(tuple, draw(points, seed=s, ratio=0.5)[2]["bev_mask_cells"])) for s in range(6)}
    assert len(masks) == 6  # C(40, 20) masks: six seeds never collide by chance


def test_dataprocessor_masks_depend_only_on_seed_epoch_index(tiny_cfg, processor_for, process):
    rng = np.random.default_rng(2)
    points = points_in_voxels(rng, random_voxels_in_cells(rng, random_cells(rng, 40)))
    cfg = tiny_cfg(ratio=0.5, shuffle=True)

    def mask_of(key, processor=None):
        np.random.seed(int(np.random.default_rng().integers(2**31)))  # global state must not matter
        out = process(processor or processor_for(cfg), points.copy(), key=key)
        return tuple(map(tuple, out["bev_mask_cells"])), out

    first, out1 = mask_of((7, 3, 11))
    shared = processor_for(cfg)
    mask_of((0, 0, 0), shared)                          # other samples in between on the same processor
    again, out2 = mask_of((7, 3, 11), shared)
    assert again == first
    for key in ("voxel_masked", "bev_mask_points", "bev_mask_point_cell", "bev_mask_density", "points"):
        np.testing.assert_array_equal(out1[key], out2[key])
    others = {mask_of(key)[0] for key in [(8, 3, 11), (7, 4, 11), (7, 3, 12)]}
    assert first not in others and len(others) == 3


def test_dataset_masks_depend_only_on_seed_epoch_index(tmp_path, tiny_cfg):
    from pcdet_bevmae.datasets import build_dataset

    rng = np.random.default_rng(4)
    for i in range(3):
        np.save(tmp_path / f"{i}.npy", points_in_voxels(rng, random_voxels_in_cells(rng, random_cells(rng, 30))))
    cfg = tiny_cfg(ratio=0.5, shuffle=True)
    cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.DATA_PATH = str(tmp_path)
    cfg.DATA_CONFIG.SAMPLED_INTERVAL.train = 1
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    ds2 = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)

    def cells(dataset, key):
        return tuple(map(tuple, dataset[key]["bev_mask_cells"]))

    assert cells(ds, (2, 1)) == cells(ds2, (2, 1)) == cells(ds, (2, 1))
    assert cells(ds, 1) == cells(ds, (0, 1))            # a plain index is epoch 0
    assert cells(ds, (3, 1)) != cells(ds, (2, 1))       # another epoch, another mask
    ds2.seed = 99
    assert cells(ds2, (2, 1)) != cells(ds, (2, 1))      # another seed, another mask


# ---------------------------------------------------------------------------------------------- targets

# Cell A = (cell_y 1, cell_x 2): x in [1.6, 2.4), y in [0.8, 1.6), centre (2.0, 1.2).
CELL_A_POINTS = (
    [[1.72 + 0.01 * i, 0.95, 1.07] for i in range(7)]   # 7 points in voxel (17, 9, 20): above the cap of 5
    + [[2.25, 1.45, -1.60], [2.27, 1.42, -1.65]]        # 2 points in voxel (22, 14, 2)
    + [[1.61, 0.81, 3.95]]                               # 1 point in voxel (16, 8, 39), near the low corner
)
CELL_A_OUT_OF_RANGE = [[2.0, 1.2, 4.5], [2.1, 1.3, -2.5]]  # above / below the z range: never targets
# Cell B = (cell_y 5, cell_x 6): x in [4.8, 5.6), y in [4.0, 4.8), centre (5.2, 4.4).
CELL_B_POINTS = [[5.55, 4.75, 0.2], [5.52, 4.71, 0.21], [5.58, 4.79, 0.25], [4.85, 4.05, -1.9]]

HAND = {
    # cell: (centre x, centre y, points, occupied voxels, sum of capped counts)
    (1, 2): (2.0, 1.2, CELL_A_POINTS, 3, 5 + 2 + 1),
    (5, 6): (5.2, 4.4, CELL_B_POINTS, 2, 3 + 1),
}


def hand_frame():
    xyz = np.array(CELL_A_POINTS + CELL_A_OUT_OF_RANGE + CELL_B_POINTS, dtype=np.float64)
    extra = np.tile([[0.5, 0.25]], (len(xyz), 1))
    return np.concatenate([xyz, extra], axis=1).astype(np.float32)


def sorted_rows(a):
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    return a[np.lexsort(a.T[::-1])]


@pytest.mark.parametrize("coord_target", ["normalized", "isotropic", "absolute"])
@pytest.mark.parametrize("density_target", ["occupied_volume", "official", "num_points"])
def test_targets_on_a_hand_made_frame(coord_target, density_target, tiny_cfg, processor_for, process):
    processor = processor_for(tiny_cfg(ratio=0.5, coord_target=coord_target, density_target=density_target))
    seen = set()
    for index in range(40):
        out = process(processor, hand_frame(), key=(0, 0, index))
        assert len(out["voxels"]) == 5
        assert sorted(out["voxel_num_points"].tolist()) == [1, 1, 2, 3, 5]   # the 7-point voxel is capped
        (cell,) = cell_set(out["bev_mask_cells"])                            # K = 2 -> exactly one masked
        seen.add(cell)
        cx, cy, pts, occupied, capped = HAND[cell]
        if coord_target == "normalized":
            want = [((x - cx) / 0.8, (y - cy) / 0.8, (z - 1.0) / 6.0) for x, y, z in pts]
        elif coord_target == "isotropic":
            want = [((x - cx) / 0.8, (y - cy) / 0.8, (z - 1.0) / 0.8) for x, y, z in pts]
        else:
            want = [(x - cx, y - cy, z - 1.0) for x, y, z in pts]
        np.testing.assert_allclose(sorted_rows(out["bev_mask_points"]), sorted_rows(want), atol=2e-6)
        assert np.all(out["bev_mask_point_cell"] == 0)
        density = {"occupied_volume": len(pts) / occupied, "official": capped / 64.0,
                   "num_points": float(len(pts))}[density_target]
        assert out["bev_mask_density"][0] == pytest.approx(density, rel=1e-6)
        if len(seen) == 2:
            break
    assert seen == set(HAND)


def test_hand_frame_literal_values(tiny_cfg, processor_for, process):
    """A few targets written out: the corner point of cell A is (-0.4875, -0.4875, 0.491667) normalized; the
    cell's densities are 10/3 (occupied volume) against 8/64 (official, capped)."""
    for density_target, value in (("occupied_volume", 10 / 3), ("official", 0.125)):
        processor = processor_for(tiny_cfg(ratio=0.5, density_target=density_target))
        for index in range(40):
            out = process(processor, hand_frame(), key=(0, 0, index))
            if cell_set(out["bev_mask_cells"]) == {(1, 2)}:
                break
        else:
            pytest.fail("cell A never masked")
        rows = sorted_rows(out["bev_mask_points"])
        np.testing.assert_allclose(rows[0], [-0.4875, -0.4875, 0.4916667], atol=2e-6)
        assert out["bev_mask_density"][0] == pytest.approx(value, rel=1e-6)


def test_normalized_targets_within_half_a_cell(tiny_cfg, processor_for, process):
    rng = np.random.default_rng(0)
    n = 6000
    xyz = rng.uniform(TINY_RANGE[:3], TINY_RANGE[3:], size=(n, 3))
    # plus points on and next to every cell face and the z limits
    edges = np.arange(0, 6.41, 0.8)
    face = np.stack([np.repeat(edges, len(edges)), np.tile(edges, len(edges))], axis=1)
    for dz, shift in ((-2.0, 0.0), (3.9999, 1e-6), (1.0, -1e-6)):
        xyz = np.concatenate([xyz, np.concatenate([face + shift, np.full((len(face), 1), dz)], axis=1)])
    points = np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 2))], axis=1)
    processor = processor_for(tiny_cfg(ratio=0.999))
    out = process(processor, points)
    targets = out["bev_mask_points"]
    assert len(targets) > 0.95 * n
    assert np.all(np.abs(targets) <= 0.5 + 1e-6), np.abs(targets).max(axis=0)


def test_every_in_range_point_of_a_masked_cell_is_a_target(tiny_cfg, processor_for, process):
    rng = np.random.default_rng(3)
    cells = random_cells(rng, 40)
    inside = points_in_voxels(rng, random_voxels_in_cells(rng, cells, (1, 6)), per_voxel=(1, 9))
    # out of range: z above and below (kept by the range filter, dropped by the voxelizer), x/y outside
    outside = np.concatenate([inside[:30] + np.array([0, 0, 6.5, 0, 0], np.float32),
                              inside[30:60] - np.array([0, 0, 6.5, 0, 0], np.float32),
                              inside[60:80] + np.array([6.5, 0, 0, 0, 0], np.float32),
                              inside[80:100] - np.array([0, 6.5, 0, 0, 0], np.float32)])
    points = rng.permutation(np.concatenate([inside, outside]))
    processor = processor_for(tiny_cfg(ratio=0.5, coord_target="absolute", max_points=5))
    out = process(processor, points, key=(0, 0, 1))
    masked_rows = {cell: row for row, cell in enumerate(map(tuple, out["bev_mask_cells"].tolist()))}

    want_per_row = defaultdict(list)
    for p in points:
        cell = brute_cell(p)
        if cell in masked_rows:
            want_per_row[masked_rows[cell]].append(p[:3].astype(np.float64))
    assert len(want_per_row) == len(masked_rows)   # every masked cell has targets
    got_rows = out["bev_mask_point_cell"]
    assert Counter(got_rows.tolist()) == {row: len(v) for row, v in want_per_row.items()}
    # and they are those very points: absolute offset + cell centre gives the point back
    for row, want in want_per_row.items():
        cy, cx = out["bev_mask_cells"][row]
        back = out["bev_mask_points"][got_rows == row] + np.array([(cx + 0.5) * 0.8, (cy + 0.5) * 0.8, 1.0])
        np.testing.assert_allclose(sorted_rows(back), sorted_rows(want), atol=2e-6)


def boundary_points(rng, n_random=3000, n_faces=1500):
    """Random points around and inside the tiny range, plus coordinates exactly on voxel faces (as float32) and
    one ulp either side, with extra weight on cell faces (multiples of 0.8 m) and the range limits. Column 3
    is a point id (exact in float32)."""
    lo, hi = np.array(TINY_RANGE[:3]), np.array(TINY_RANGE[3:])
    xyz = rng.uniform(lo - 0.3, hi + 0.3, size=(n_random, 3)).astype(np.float32)
    k = rng.integers(0, 65, size=(n_faces, 3))
    k[: n_faces // 2, :2] = 8 * rng.integers(0, 9, size=(n_faces // 2, 2))        # cell faces in x and y
    faces = np.array(TINY_RANGE[:3], np.float32) + k.astype(np.float32) * np.array(VOXEL, np.float32)
    faces[:, 2] = np.minimum(faces[:, 2], 4.0)
    jitter = rng.integers(-1, 2, size=faces.shape)
    faces = np.where(jitter > 0, np.nextafter(faces, np.float32(np.inf)),
                     np.where(jitter < 0, np.nextafter(faces, np.float32(-np.inf)), faces)).astype(np.float32)
    limits = np.array([[0, 0, -2], [6.4, 6.4, 4], [6.3999996, 6.3999996, 3.9999998], [0.8, 1.6, 0]], np.float32)
    xyz = np.concatenate([xyz, faces, limits]).astype(np.float32)
    ids = np.arange(len(xyz), dtype=np.float32)
    return np.concatenate([xyz, ids[:, None], np.zeros((len(xyz), 1), np.float32)], axis=1)


def spconv_cells_of_points(out):
    """{point id: (cell_y, cell_x)} for every point spconv's voxelizer stored, from its voxel coordinates."""
    cells = {}
    for voxel, num, (iz, iy, ix) in zip(out["voxels"], out["voxel_num_points"], out["voxel_coords"]):
        for row in voxel[:num]:
            cells[int(row[3])] = (int(iy) // STRIDE, int(ix) // STRIDE)
    return cells


def test_masking_assigns_points_to_cells_as_spconv_voxelizes_them(tiny_cfg, processor_for, process):
    """Boundaries included, a point is a target of a masked cell exactly when spconv put it into a voxel of that
    cell; points spconv drops are never targets. Hence every masked cell has at least one target point."""
    rng = np.random.default_rng(11)
    points = boundary_points(rng)
    cfg = tiny_cfg(ratio=0.5, max_points=64, coord_target="absolute")  # a cap no voxel reaches: all stored
    cfg.DATA_CONFIG.DATA_PROCESSOR = [s for s in cfg.DATA_CONFIG.DATA_PROCESSOR
                                      if s.NAME != "mask_points_and_boxes_outside_range"]
    processor = processor_for(cfg)
    for seed in range(3):
        out = process(processor, points, key=(seed, 0, 0))
        assert out["voxel_num_points"].max() < 64
        stored = spconv_cells_of_points(out)
        assert len(stored) > 2500
        rows = {cell: r for r, cell in enumerate(map(tuple, out["bev_mask_cells"].tolist()))}
        assert 20 <= len(rows) <= 44
        # the targets, as points again (absolute offset + cell centre), per masked cell
        got = defaultdict(list)
        for offset, r in zip(out["bev_mask_points"].astype(np.float64), out["bev_mask_point_cell"]):
            cy, cx = out["bev_mask_cells"][r]
            got[int(r)].append(offset + [(cx + 0.5) * 0.8, (cy + 0.5) * 0.8, 1.0])
        want = defaultdict(list)
        for p in points:
            cell = stored.get(int(p[3]))
            if cell in rows:
                want[rows[cell]].append(p[:3].astype(np.float64))
        assert sorted(got) == sorted(want) == list(range(len(rows)))       # every masked cell has targets
        for r in want:
            assert len(got[r]) == len(want[r]), r      # exact: a point in the wrong cell changes two counts
            g, w = np.array(got[r]), np.array(want[r])
            dist = np.abs(g[:, None, :] - w[None, :, :]).max(axis=2)
            assert dist.min(axis=1).max() < 2e-6 and dist.min(axis=0).max() < 2e-6, r


def test_collate_batch_indices_and_cell_offsets(tiny_cfg, processor_for, process):
    processor = processor_for(tiny_cfg(ratio=0.5))
    samples = []
    for index, k in enumerate([12, 1, 5, 30]):     # the second sample has no masked cell
        rng = np.random.default_rng(100 + index)
        pts = points_in_voxels(rng, random_voxels_in_cells(rng, random_cells(rng, k)))
        sample = process(processor, pts, key=(0, 0, index))
        sample.pop("sample_rng_key")
        sample["frame_id"] = f"f{index}"
        samples.append(sample)
    assert len(samples[1]["bev_mask_cells"]) == 0
    batch = collate_batch(samples)
    assert batch["batch_size"] == 4 and batch["frame_id"] == ["f0", "f1", "f2", "f3"]

    for key, width in (("points", 5), ("voxel_coords", 3), ("bev_mask_cells", 2)):
        col = batch[key]
        assert col.shape[1] == width + 1
        want_b = np.concatenate([np.full(len(s[key]), b) for b, s in enumerate(samples)])
        np.testing.assert_array_equal(col[:, 0], want_b)
        np.testing.assert_array_equal(col[:, 1:], np.concatenate([s[key] for s in samples]))
    for key in ("voxels", "voxel_num_points", "voxel_masked", "bev_mask_points", "bev_mask_density"):
        np.testing.assert_array_equal(batch[key], np.concatenate([s[key] for s in samples]))

    cells, point_cell = batch["bev_mask_cells"], batch["bev_mask_point_cell"]
    assert len(point_cell) == sum(len(s["bev_mask_point_cell"]) for s in samples)
    j = 0
    for b, s in enumerate(samples):
        for local in s["bev_mask_point_cell"]:
            row = int(point_cell[j])
            assert cells[row, 0] == b                                  # a cell of the right sample
            np.testing.assert_array_equal(cells[row, 1:], s["bev_mask_cells"][local])  # the same cell
            j += 1
    assert point_cell.max() == len(cells) - 1


def test_non_square_grid_with_a_partial_last_cell():
    """Range 6.5 x 4.8 m: 65 x 48 voxels -> 9 x 6 cells (the last column of cells is 1 voxel wide), the cell
    grid the stride-8 encoder produces (ceil at each stride-2 layer)."""
    pcr = [0.0, 0.0, -2.0, 6.5, 4.8, 4.0]
    pts = np.array([[6.45, 4.75, 0.0, 0, 0],     # voxel (64, 47) -> cell (y 5, x 8)
                    [0.05, 0.05, 0.0, 0, 0],     # cell (0, 0)
                    [3.30, 2.50, 1.0, 0, 0]],    # voxel (33, 25) -> cell (3, 4)
                   dtype=np.float32)
    coords = np.array([[13, 47, 64], [13, 0, 0], [20, 25, 33]], dtype=np.int32)
    seen = set()
    for seed in range(30):
        out = draw_bev_mask(coords, np.ones(3, np.int32), pts, np.random.default_rng(seed), 0.5, STRIDE, VOXEL, pcr,
                            coord_target="absolute")
        assert len(out["bev_mask_cells"]) == 2  # round(1.5) = 2 of 3
        masked = cell_set(out["bev_mask_cells"])
        assert masked <= {(5, 8), (0, 0), (3, 4)}
        np.testing.assert_array_equal(out["voxel_masked"], [(5, 8) in masked, (0, 0) in masked, (3, 4) in masked])
        centres = {(5, 8): (6.8, 4.4), (0, 0): (0.4, 0.4), (3, 4): (3.6, 2.8)}
        for row, cell in enumerate(map(tuple, out["bev_mask_cells"].tolist())):
            (j,) = np.flatnonzero(out["bev_mask_point_cell"] == row)
            p = pts[[(5, 8), (0, 0), (3, 4)].index(cell)]
            np.testing.assert_allclose(out["bev_mask_points"][j], [p[0] - centres[cell][0], p[1] - centres[cell][1],
                                                                   p[2] - 1.0], atol=1e-6)
        seen |= masked
    assert seen == {(5, 8), (0, 0), (3, 4)}
