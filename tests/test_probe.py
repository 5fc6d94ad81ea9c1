"""The transfer probe: heatmap targets, center-distance AP, and a frozen encoder.

Expected values are worked out by hand in the comments, not by calling the code under test.
"""
import math

import numpy as np
import pytest
import torch
from conftest import REPO
from easydict import EasyDict

from pcdet_bevmae.geometry import BevCells
from pcdet_bevmae.probe.metrics import average_precision, decode_peaks, evaluate
from pcdet_bevmae.probe.targets import build_targets

# 8 x 8 cells of 0.8 m starting at (0, 0): cell (row iy, column ix) covers x in [0.8 ix, 0.8 ix + 0.8).
GRID = BevCells.of([0.0, 0.0, -2.0, 6.4, 6.4, 4.0], [0.8, 0.8, 0.15], 1, dtype=np.float64)


# ----------------------------------------------------------------------------- targets

def test_heatmap_of_a_hand_placed_box():
    # A box at x = 2.0, y = 3.0: fx = 2.0 / 0.8 = 2.5, fy = 3.75 -> column 2, row 3, offset (0.5, 0.75).
    # Footprint 8 m x 4.5 m: sqrt(36) = 6 m, half of it 3 m = 3.75 cells -> radius 3, sigma = 7 / 6.
    box = [[2.0, 3.0, 1.0, 8.0, 4.5, 2.0, 0.3]]
    t = build_targets(GRID, box, [1], num_classes=3, min_radius=1)
    heat = t.heatmap
    assert heat.shape == (3, 8, 8)
    assert heat[1, 3, 2] == pytest.approx(1.0)
    assert heat[1].max() == pytest.approx(1.0) and np.argwhere(heat[1] == heat[1].max()).tolist() == [[3, 2]]
    two_sigma_sq = 2 * (7 / 6) ** 2  # 49 / 18
    assert heat[1, 3, 3] == pytest.approx(math.exp(-1 / two_sigma_sq))      # one column right
    assert heat[1, 4, 3] == pytest.approx(math.exp(-2 / two_sigma_sq))      # diagonal
    assert heat[1, 3, 5] == pytest.approx(math.exp(-9 / two_sigma_sq))      # three columns right: edge of window
    assert heat[1, 0, 2] == pytest.approx(math.exp(-9 / two_sigma_sq))      # three rows down
    assert heat[1, 3, 6] == 0.0                                              # four columns: outside the window
    assert heat[1, 7, 2] == 0.0
    assert heat[0].sum() == 0.0 and heat[2].sum() == 0.0                     # other classes untouched
    assert t.centers.tolist() == [[1, 3, 2]]
    np.testing.assert_allclose(t.offsets, [[0.5, 0.75]], atol=1e-6)
    np.testing.assert_allclose(t.centers_xy, [[2.0, 3.0]])


def test_small_boxes_get_the_minimum_radius_and_overlaps_keep_the_max():
    # Pedestrian-sized boxes (0.8 x 0.8 m: sqrt = 0.8 m / 1.6 = 0.5 cells -> floor 0 -> min_radius 1, sigma 0.5).
    # Centers at columns 2 and 4 of row 1: column 3 lies one cell from both, exp(-1 / (2 * 0.25)) = exp(-2).
    boxes = [[2.0, 1.0, 0.9, 0.8, 0.8, 1.8, 0.0], [3.6, 1.0, 0.9, 0.8, 0.8, 1.8, 0.0],
             [50.0, 1.0, 0.9, 0.8, 0.8, 1.8, 0.0],   # outside the grid: left out
             [5.0, 5.0, 0.9, 0.8, 0.8, 1.8, 0.0]]    # label -1: no probed class
    t = build_targets(GRID, boxes, [0, 0, 0, -1], num_classes=1, min_radius=1)
    heat = t.heatmap[0]
    assert heat[1, 2] == pytest.approx(1.0) and heat[1, 4] == pytest.approx(1.0)
    assert heat[1, 3] == pytest.approx(math.exp(-2))
    assert heat[1, 5] == pytest.approx(math.exp(-2)) and heat[1, 6] == 0.0   # radius 1
    assert heat[2, 3] == pytest.approx(math.exp(-4))                         # diagonal of both
    assert len(t.centers) == 2 and heat[6, 6] == 0.0


def test_a_center_on_the_grids_lower_edge_is_inside_and_on_its_upper_edge_outside():
    # Cells cover [0, 6.4) in x and y: x = 0 is column 0, x = 6.39 column 7 (6.39 / 0.8 = 7.99), x = 6.4 and
    # x = -0.01 lie outside, as does y = 6.4.
    boxes = [[0.0, 0.0, 0, 1, 1, 1, 0], [6.39, 6.39, 0, 1, 1, 1, 0], [6.4, 3.0, 0, 1, 1, 1, 0],
             [-0.01, 3.0, 0, 1, 1, 1, 0], [3.0, 6.4, 0, 1, 1, 1, 0]]
    t = build_targets(GRID, boxes, [0] * 5, num_classes=1)
    assert t.centers.tolist() == [[0, 0, 0], [0, 7, 7]]
    np.testing.assert_allclose(t.centers_xy, [[0.0, 0.0], [6.39, 6.39]])


def test_batch_targets_follow_the_batch_order():
    # Frame A: a class-0 box at (2.0, 3.0) -> row 3, column 2. Frame B: a class-1 box at (0.4, 0.4) -> row 0,
    # column 0, offset (0.5, 0.5). Batch [B, A]: B's center is batch 0, A's batch 1, heatmaps in that order.
    from pcdet_bevmae.probe.head import batch_targets

    a = build_targets(GRID, [[2.0, 3.0, 1.0, 4.0, 2.0, 1.5, 0.0]], [0], num_classes=2)
    b = build_targets(GRID, [[0.4, 0.4, 1.0, 0.8, 0.8, 1.7, 0.0]], [1], num_classes=2)
    heat, centers, offsets, boxes = batch_targets([a, b], [1, 0])
    assert heat.shape == (2, 2, 8, 8) and heat[0, 1, 0, 0] == 1.0 and heat[1, 0, 3, 2] == 1.0
    assert heat[0, 0].sum() == 0.0 and heat[1, 1].sum() == 0.0
    assert centers.tolist() == [[0, 1, 0, 0], [1, 0, 3, 2]]
    np.testing.assert_allclose(offsets.numpy(), [[0.5, 0.5], [0.5, 0.75]], atol=1e-6)
    np.testing.assert_allclose(boxes[:, :2].numpy(), [[1.0, math.log(0.8)], [1.0, math.log(4.0)]], rtol=1e-6)


def test_the_encoder_pass_refuses_masked_batches_and_a_training_module_of_a_frozen_encoder():
    from pcdet_bevmae.probe.errors import ProbeError
    from pcdet_bevmae.probe.features import encoder_output

    class AddOne(torch.nn.Module):
        def forward(self, batch):
            return {**batch, "spatial_features": batch["spatial_features"] + 1}

    modules = [AddOne().eval(), AddOne().eval()]
    batch = {"spatial_features": torch.zeros(1, 2, 3, 3)}
    assert torch.equal(encoder_output(modules, batch, frozen=True)["spatial_features"], torch.full((1, 2, 3, 3), 2.0))
    masked = dict(batch, voxel_masked=torch.ones(1))
    with pytest.raises(ProbeError, match="masking must be off"):
        encoder_output(modules, masked)
    assert encoder_output(modules, masked, masked=True)["spatial_features"].max() == 2.0
    modules[1].train()
    assert encoder_output(modules, batch)["spatial_features"].max() == 2.0
    with pytest.raises(ProbeError, match="AddOne is in training mode"):
        encoder_output(modules, batch, frozen=True)


# ----------------------------------------------------------------------------- AP

def _frame(scores, xy):
    return np.asarray(scores, dtype=np.float64), np.asarray(xy, dtype=np.float64).reshape(-1, 2)


TRUTHS = [np.array([[0.0, 0.0], [10.0, 0.0]]), np.array([[5.0, 5.0], [20.0, 20.0]])]


def test_perfect_predictions_give_one():
    preds = [_frame([0.9, 0.8], [[0.2, 0.1], [10.0, -0.3]]), _frame([0.7, 0.6], [[5.0, 5.0], [20.5, 20.0]])]
    assert average_precision(preds, TRUTHS, 1.0) == pytest.approx(1.0)
    assert average_precision(preds, TRUTHS, 2.0) == pytest.approx(1.0)


def test_predictions_shifted_past_the_threshold_give_zero():
    # Every prediction 1.5 m off its center: a miss at 1 m, a hit at 2 m.
    preds = [_frame([0.9, 0.8], [[1.5, 0.0], [10.0, 1.5]]), _frame([0.7, 0.6], [[3.5, 5.0], [20.0, 18.5]])]
    assert average_precision(preds, TRUTHS, 1.0) == 0.0
    assert average_precision(preds, TRUTHS, 2.0) == pytest.approx(1.0)


def test_half_right_sets_by_hand():
    # 2 true centers, the top-scored prediction right, the other 5 m off: recall 1/2 at precision 1 -> AP 0.5.
    truths = [np.array([[0.0, 0.0]]), np.array([[10.0, 0.0]])]
    right_first = [_frame([0.9], [[0.3, 0.0]]), _frame([0.8], [[15.0, 0.0]])]
    assert average_precision(right_first, truths, 1.0) == pytest.approx(0.5)
    # The wrong one scored higher: the hit comes at rank 2, precision 1/2 -> AP 1/2 * 1/2 = 0.25.
    wrong_first = [_frame([0.7], [[0.3, 0.0]]), _frame([0.8], [[15.0, 0.0]])]
    assert average_precision(wrong_first, truths, 1.0) == pytest.approx(0.25)


def test_ap_with_duplicates_and_interpolation_by_hand():
    # 4 true centers in one frame; 5 predictions by score: hit, duplicate of the first center (a miss: that center is
    # claimed and the next nearest is 9.8 m away), hit, hit, miss. The 4th center is never found.
    # Precision at ranks 1..5: 1, 1/2, 2/3, 3/4, 3/5. At the hits (ranks 1, 3, 4) the monotone precision (best at
    # that rank or beyond) is 1, max(2/3, 3/4, 3/5) = 3/4, 3/4. AP = (1 + 3/4 + 3/4) / 4 = 0.625
    # (without the monotone step it would be (1 + 2/3 + 3/4) / 4 = 0.604).
    truths = [np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])]
    preds = [_frame([0.9, 0.8, 0.7, 0.6, 0.5], [[0.1, 0.0], [0.2, 0.0], [10.0, 0.5], [20.3, 0.0], [50.0, 0.0]])]
    assert average_precision(preds, truths, 1.0) == pytest.approx(0.625)
    assert math.isnan(average_precision(preds, [np.zeros((0, 2))], 1.0))  # no true centers: no AP


def test_evaluate_means_over_classes_with_boxes():
    # Class 0 perfect (AP 1 at both thresholds), class 1 off by 1.5 m (0 at 1 m, 1 at 2 m), class 2 no boxes.
    preds = [[_frame([0.9], [[0.0, 0.0]]), _frame([0.9], [[6.5, 5.0]]), _frame([0.5], [[1.0, 1.0]])]]
    truths = [[np.array([[0.0, 0.0]]), np.array([[5.0, 5.0]]), np.zeros((0, 2))]]
    result = evaluate(preds, truths, ["a", "b", "c"])
    assert result["mean"][1.0] == pytest.approx(0.5) and result["mean"][2.0] == pytest.approx(1.0)
    assert result["probe_map"] == pytest.approx(0.75)
    assert math.isnan(result["ap"]["c"][1.0]) and result["num_gt"] == {"a": 1, "b": 1, "c": 0}


def test_decoded_peaks_land_on_targets():
    # A target heatmap decoded with its own offsets gives back the box center, and local-max NMS keeps one peak.
    t = build_targets(GRID, [[2.0, 3.0, 1.0, 8.0, 4.5, 2.0, 0.0]], [0], num_classes=1)
    offset = np.zeros((2, 8, 8), dtype=np.float32)
    offset[:, 3, 2] = t.offsets[0]
    scores, xy = decode_peaks(t.heatmap, GRID, offset, top_k=5)[0]
    assert len(scores) == 1 and scores[0] == pytest.approx(1.0)
    np.testing.assert_allclose(xy[0], [2.0, 3.0], atol=1e-5)
    # Without offsets the peak sits at its cell's center: (2.5 * 0.8, 3.5 * 0.8) = (2.0, 2.8).
    np.testing.assert_allclose(decode_peaks(t.heatmap, GRID, None)[0][1][0], [2.0, 2.8], atol=1e-6)



# ----------------------------------------------------------------------------- boxes: targets, decoding, box AP

def test_box_targets_of_a_hand_placed_box():
    # z 1.0, l 4 / w 2 / h 1.5 -> log 1.386 / 0.693 / 0.405; heading pi/6 -> sin 0.5, cos 0.866.
    t = build_targets(GRID, [[2.0, 3.0, 1.0, 4.0, 2.0, 1.5, math.pi / 6]], [0], num_classes=1)
    np.testing.assert_allclose(t.box_targets[0], [1.0, math.log(4.0), math.log(2.0), math.log(1.5), 0.5,
                                                  math.sqrt(3) / 2], rtol=1e-6)
    np.testing.assert_allclose(t.boxes[0], [2.0, 3.0, 1.0, 4.0, 2.0, 1.5, math.pi / 6])


def test_decoded_boxes_are_the_box_code_read_at_the_peak():
    t = build_targets(GRID, [[2.0, 3.0, 1.0, 4.0, 2.0, 1.5, 2.5]], [0], num_classes=1)
    offset = np.zeros((2, 8, 8), dtype=np.float32)
    offset[:, 3, 2] = t.offsets[0]
    box = np.zeros((6, 8, 8), dtype=np.float32)
    box[:, 3, 2] = t.box_targets[0]
    scores, xy, boxes = decode_peaks(t.heatmap, GRID, offset, top_k=5, box=box)[0]
    np.testing.assert_allclose(boxes[0], [2.0, 3.0, 1.0, 4.0, 2.0, 1.5, 2.5], atol=1e-5)


def _box_frame(scores, boxes):
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return np.asarray(scores, dtype=np.float64), boxes[:, :2].copy(), boxes


def test_box_ap_by_hand_iou_not_distance_decides():
    # One true 4 x 2 car. Prediction A: centre 0.1 m off, right size -> IoU (3.9 * 2) / (8 + 8 - 7.8) = 0.951.
    # Prediction B: centre exact, turned by 90 degrees -> overlap 2 x 2 = 4, IoU 4 / (8 + 8 - 4) = 1/3 < 0.5.
    # Both lie within 1 m of the centre, so the centre AP cannot tell them apart; the box AP can.
    truth = [np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])]
    a_first = [_box_frame([0.9, 0.8], [[0.1, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 1.5708]])]
    b_first = [_box_frame([0.8, 0.9], [[0.1, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 1.5708]])]
    from pcdet_bevmae.probe.metrics import box_average_precision, iou_threshold

    assert box_average_precision(a_first, truth, 0.5) == pytest.approx(1.0)
    assert box_average_precision(b_first, truth, 0.5) == pytest.approx(0.5)  # the hit at rank 2: precision 1/2
    assert average_precision(b_first, truth, 1.0) == pytest.approx(1.0)     # B claims the centre first
    assert box_average_precision(b_first, truth, 0.3) == pytest.approx(1.0)  # 1/3 >= 0.3: B is a hit there
    assert iou_threshold("Vehicle") == 0.5 and iou_threshold("car") == 0.5
    assert iou_threshold("Pedestrian") == 0.3 and iou_threshold("Cyclist") == 0.3


def test_evaluate_gives_box_map_per_class_threshold():
    # A pedestrian box 0.2 m off: IoU of two 0.8 x 0.8 squares shifted 0.2 m = 0.48 / 0.8 = 0.6 -> a hit at 0.3.
    # A car turned 60 degrees from the truth: a miss at 0.5 (its IoU, below 0.5, is checked in test_box_iou).
    ped = [[0.2, 0.0, 0.0, 0.8, 0.8, 1.7, 0.0]]
    car = [[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi / 3]]
    preds = [[_box_frame([0.9], car), _box_frame([0.9], ped)]]
    truths = [[np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]), np.array([[0.0, 0.0, 0.0, 0.8, 0.8, 1.7, 0.0]])]]
    result = evaluate(preds, truths, ["Vehicle", "Pedestrian"])
    assert result["box_ap"] == {"Vehicle": 0.0, "Pedestrian": pytest.approx(1.0)}
    assert result["box_map"] == pytest.approx(0.5) and result["box_iou"] == {"Vehicle": 0.5, "Pedestrian": 0.3}
    assert result["probe_map"] == pytest.approx(1.0)  # both centres within 1 m

def test_box_errors_pair_each_true_box_with_its_nearest_prediction():
    from pcdet_bevmae.probe.metrics import box_errors

    # Frame 0: truth 4 x 2 at (10, 0), heading 0. Nearest prediction 0.3 m off, 2 x 4 turned 90 degrees: the same
    #   footprint shifted 0.3 m -> IoU (3.7 * 2) / (16 - 7.4) = 0.8605; heading error 90, length -2, width +2.
    #   A farther prediction (20, 0) is not the nearest.
    # Frame 1: truth 4 x 2 at (0, 0), heading 180 deg; prediction 0.5 m off in y, 4.5 x 2, heading 0: half a
    #   turn away, so heading error 0; length +0.5, width 0; IoU of 4 x 2 against 4.5 x 2 shifted 0.5 m across:
    #   overlap 4 * 1.5 = 6, union 8 + 9 - 6 = 11 -> 0.5455.
    # Frame 2: the only prediction is 3 m away: not within 1 m, left out of the medians.
    preds = [_box_frame([0.9, 0.8], [[10.3, 0, 0, 2.0, 4.0, 1.5, math.pi / 2], [20, 0, 0, 4, 2, 1.5, 0]]),
             _box_frame([0.5], [[0.0, 0.5, 0, 4.5, 2.0, 1.5, 0.0]]),
             _box_frame([0.7], [[8.0, 5.0, 0, 4, 2, 1.5, 0]])]
    truths = [np.array([[10.0, 0, 0, 4, 2, 1.5, 0]]), np.array([[0.0, 0, 0, 4, 2, 1.5, math.pi]]),
              np.array([[5.0, 5.0, 0, 4, 2, 1.5, 0]])]
    out = box_errors(preds, truths)
    assert (out["true"], out["within"]) == (3, 2)
    assert out["heading_deg"] == pytest.approx(45.0)
    assert out["length_m"] == pytest.approx((-2 + 0.5) / 2) and out["width_m"] == pytest.approx(1.0)
    assert out["iou"] == pytest.approx((7.4 / 8.6 + 6 / 11) / 2, abs=1e-9)


# ----------------------------------------------------------------------------- the frozen encoder

PROBE_RANGE = [-6.4, -6.4, -2.0, 6.4, 6.4, 4.0]  # 64 x 64 x 40 voxels of 0.2 m -> 8 x 8 BEV cells of 1.6 m


@pytest.fixture(scope="module")
def tiny_scenes(tmp_path_factory):
    from pcdet_bevmae.demo import write_waymo_processed

    out = tmp_path_factory.mktemp("probe_scenes")
    write_waymo_processed(out, num_sequences=2, frames_per_sequence=2, seed=3, num_beams=16, azimuth_steps=256,
                          processed_tag="waymo_processed_data_v0_5_0", progress=False, max_range=12.0)
    return out


def _demo_cfg(data_path):
    from pcdet_bevmae.config import cfg_from_yaml_file
    from pcdet_bevmae.schema import validate_config

    cfg = cfg_from_yaml_file(REPO / "cfgs" / "demo" / "bevmae_demo.yaml")
    cfg.DATA_CONFIG.DATA_PATH = str(data_path)
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = list(PROBE_RANGE)
    return validate_config(cfg)


def _opts(**kw):
    base = dict(classes=None, train_frames=None, val_frames=None, val_data=None, min_radius=1, min_points=1,
                cache_dir=None, epochs=2, lr=1e-3, batch_size=2, hidden=8, no_offset=False, top_k=10)
    base.update(kw)
    return EasyDict(base)


def test_probe_keeps_the_encoder_frozen(tiny_scenes, tmp_path, one_thread):
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
    from pcdet_bevmae.probe import cli, run

    cfg = _demo_cfg(tiny_scenes)
    setup = run.ProbeSetup(cfg, tiny_scenes, _opts())
    assert "voxel_masked" not in setup.train.dataset[0]  # masking off
    assert len(setup.train) == 2 and len(setup.val) == 2  # train split: sequence 0, val split: sequence 1

    # A "pre-trained" encoder: random weights and non-trivial BatchNorm statistics, saved as a checkpoint.
    source = run.build_probe_model(cfg, setup.train.dataset, seed=7)
    for module in source.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.running_mean.uniform_(-0.1, 0.1)
            module.running_var.uniform_(0.5, 1.5)
    ckpt = tmp_path / "pretrained.pth"
    save_checkpoint(checkpoint_state(source), ckpt)

    model, key = setup.encoder(ckpt=str(ckpt))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    for k, v in source.state_dict().items():
        if k.startswith(("vfe.", "backbone_3d.")):
            assert torch.equal(before[k], v), f"{k} not loaded from the checkpoint"
    train, val = setup.features(model, key)
    results = [setup.probe(train, val, seed) for seed in (0, 1)]
    after = model.state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert changed == [], f"the probe changed encoder tensors: {changed[:5]}"
    assert all(p.grad is None and not p.requires_grad for p in model.parameters())
    assert all(0.0 <= r["probe_map"] <= 1.0 or math.isnan(r["probe_map"]) for r in results)

    # Features are computed once per frame and are the frozen encoder's: recomputing gives the same maps.
    again, _ = setup.features(model, key)
    assert torch.equal(again, train) and train.shape[1:] == (256, 8, 8)


def test_command_line_compare(tiny_scenes, tmp_path, capsys, one_thread):
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
    from pcdet_bevmae.probe import cli, run
    from pcdet_bevmae.probe.features import open_frames, probe_data_config

    cfg = _demo_cfg(tiny_scenes)
    frames, _ = open_frames(probe_data_config(cfg.DATA_CONFIG))
    ckpt = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(run.build_probe_model(cfg, frames.dataset, seed=1)), ckpt)
    cli.main(["--cfg_file", str(REPO / "cfgs" / "demo" / "bevmae_demo.yaml"), "--data", str(tiny_scenes),
              "--compare", str(ckpt), "--epochs", "1", "--seeds", "2", "--hidden", "8", "--cache_dir",
              str(tmp_path / "cache"), "--set", "DATA_CONFIG.POINT_CLOUD_RANGE", str(PROBE_RANGE)])
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("probe_map=") and any(line.startswith("difference  mean") for line in out)
    assert len(list((tmp_path / "cache").glob("*/*/*.npy"))) == 3 * 4  # 1 checkpoint + 2 random encoders, 4 frames


def test_cached_held_out_features_are_not_the_labelled_frames_of_the_same_id(tiny_scenes, tmp_path, one_thread):
    """Generated sets share frame ids (every set's first frame is 000000...): with --cache_dir and --val_data the
    held-out maps must be those of the held-out data, as computed without a cache."""
    import shutil

    from pcdet_bevmae.demo import write_waymo_processed
    from pcdet_bevmae.probe import run

    other = tmp_path / "other_scenes"
    write_waymo_processed(other, num_sequences=2, frames_per_sequence=2, seed=11, num_beams=16, azimuth_steps=256,
                          processed_tag="waymo_processed_data_v0_5_0", progress=False, max_range=12.0)
    cfg = _demo_cfg(tiny_scenes)
    cached = run.ProbeSetup(cfg, tiny_scenes, _opts(val_data=str(other), cache_dir=str(tmp_path / "cache")))
    plain = run.ProbeSetup(cfg, tiny_scenes, _opts(val_data=str(other)))
    assert [cached.train.frame_id(k) for k in range(2)] == [cached.val.frame_id(k) for k in range(2)]  # ids repeat
    model, key = cached.encoder(seed=0)
    train, val = cached.features(model, key)
    train_plain, val_plain = plain.features(model, key)
    assert torch.equal(train, train_plain) and torch.equal(val, val_plain)
    assert not torch.equal(train, val)
    again_train, again_val = cached.features(model, key)  # now read back from the cache
    assert torch.equal(again_val, val_plain) and torch.equal(again_train, train_plain)
    shutil.rmtree(other)


def test_the_frozen_probe_caps_its_frames_and_picks_a_device():
    from argparse import Namespace

    from pcdet_bevmae.probe.cli import FROZEN_TRAIN_FRAMES, FROZEN_VAL_FRAMES, frame_limits, pick_device

    args = Namespace(train_frames=None, val_frames=None)
    frame_limits(args, frozen=True)
    assert (args.train_frames, args.val_frames) == (FROZEN_TRAIN_FRAMES, FROZEN_VAL_FRAMES) == (200, 100)
    args = Namespace(train_frames="all", val_frames="7")
    frame_limits(args, frozen=True)
    assert (args.train_frames, args.val_frames) == (None, 7)
    args = Namespace(train_frames="2,4", val_frames=None)           # the fine-tuning sweep: a list, every frame
    frame_limits(args, frozen=False)
    assert (args.train_frames, args.val_frames) == ("2,4", None)
    for bad in ("2,4", "0", "x"):
        with pytest.raises(SystemExit, match="--train_frames"):
            frame_limits(Namespace(train_frames=bad, val_frames=None), frozen=True)
    assert pick_device("cpu") == "cpu"
    assert pick_device(None) == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="--device cuda: torch sees no GPU"):
            pick_device("cuda")
