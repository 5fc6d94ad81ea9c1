"""Chamfer and density losses against brute-force loops."""
import numpy as np
import pytest
import torch

from pcdet_bevmae.models import losses
from pcdet_bevmae.models.losses import density_loss, masked_chamfer


@pytest.fixture(params=["compiled", "torch"])
def nearest_impl(request, monkeypatch):
    """Both nearest-pair searches: the compiled one CPU tensors take, and the torch one other devices take."""
    if request.param == "torch":
        monkeypatch.setattr(losses, "_nearest_pairs", losses._nearest_pairs_torch)
    return request.param


def brute_chamfer(pred, gt, gt_cell):
    """Per cell: mean over predictions of the nearest squared distance to a target point, plus the mean over
    target points of the nearest squared distance to a prediction; then the mean over cells. Plain loops."""
    per_cell = []
    for m in range(pred.shape[0]):
        targets = [gt[j] for j in range(gt.shape[0]) if int(gt_cell[j]) == m]
        assert targets, "each cell needs a target point"
        preds = [pred[m, i] for i in range(pred.shape[1])]
        p_to_q = [min(((p - q) ** 2).sum() for q in targets) for p in preds]
        q_to_p = [min(((q - p) ** 2).sum() for p in preds) for q in targets]
        per_cell.append(sum(p_to_q) / len(p_to_q) + sum(q_to_p) / len(q_to_p))
    return sum(per_cell) / len(per_cell)


def ragged_case(sizes, num_pred, seed):
    gen = torch.Generator().manual_seed(seed)
    pred = torch.rand(len(sizes), num_pred, 3, generator=gen, dtype=torch.float64) - 0.5
    cells = torch.cat([torch.full((n,), m, dtype=torch.long) for m, n in enumerate(sizes)])
    order = torch.randperm(len(cells), generator=gen)  # target points of a cell are not contiguous
    cells = cells[order]
    gt = torch.rand(len(cells), 3, generator=gen, dtype=torch.float64) - 0.5
    return pred, gt, cells


@pytest.mark.parametrize("sizes,num_pred", [
    ([7, 1, 3, 12], 5),        # cells of different sizes, one with a single point
    ([1], 20),                 # one cell, one point
    ([4, 30, 2], 1),           # one prediction per cell
    ([25, 3, 1, 1, 9, 40], 20),
])
def test_masked_chamfer_matches_brute_force(sizes, num_pred, nearest_impl):
    pred, gt, cells = ragged_case(sizes, num_pred, seed=len(sizes) * 100 + num_pred)
    got = masked_chamfer(pred, gt, cells)
    want = brute_chamfer(pred, gt, cells)
    assert got.dtype == torch.float64
    assert got.item() == pytest.approx(want.item(), rel=1e-12, abs=1e-15)


def test_masked_chamfer_single_point_cell_by_hand():
    # One cell, target (0,0,0); predictions (1,0,0) and (0,2,0).
    # pred->gt: (1 + 4) / 2 = 2.5; gt->pred: min(1, 4) = 1; total 3.5.
    pred = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]], dtype=torch.float64)
    gt = torch.zeros(1, 3, dtype=torch.float64)
    assert masked_chamfer(pred, gt, torch.zeros(1, dtype=torch.long)).item() == pytest.approx(3.5)
    # Two cells: the second (target (0,0,1), predictions at (0,0,0) and (0,0,3)): pred->gt (1+4)/2, gt->pred 1.
    pred2 = torch.cat([pred, torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 3.0]]], dtype=torch.float64)])
    gt2 = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    cells2 = torch.tensor([1, 0])
    assert masked_chamfer(pred2, gt2, cells2).item() == pytest.approx((3.5 + 3.5) / 2)


@pytest.mark.parametrize("sizes,num_pred", [([7, 1, 3, 12], 5), ([2, 9], 20)])
def test_masked_chamfer_gradient_matches_brute_force_autograd(sizes, num_pred, nearest_impl):
    pred, gt, cells = ragged_case(sizes, num_pred, seed=7)
    pred_a = pred.clone().requires_grad_(True)
    gt_a = gt.clone().requires_grad_(True)
    grad_pred, grad_gt = torch.autograd.grad(masked_chamfer(pred_a, gt_a, cells), (pred_a, gt_a))
    pred_b = pred.clone().requires_grad_(True)
    gt_b = gt.clone().requires_grad_(True)
    want_pred, want_gt = torch.autograd.grad(brute_chamfer(pred_b, gt_b, cells), (pred_b, gt_b))
    assert grad_pred.abs().sum() > 0
    torch.testing.assert_close(grad_pred, want_pred, rtol=1e-10, atol=1e-13)
    torch.testing.assert_close(grad_gt, want_gt, rtol=1e-10, atol=1e-13)


def test_masked_chamfer_float32_close_to_float64(nearest_impl):
    pred, gt, cells = ragged_case([5, 1, 8], 20, seed=3)
    got = masked_chamfer(pred.float(), gt.float(), cells.int())  # int32 cell ids, as collate delivers them
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(brute_chamfer(pred, gt, cells).item(), rel=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_two_nearest_pair_searches_agree_ties_included(dtype):
    """Ties (repeated predictions and target points) resolve to the first index in both searches."""
    pred, gt, cells = ragged_case([6, 1, 40, 3], 20, seed=11)
    pred, gt = pred.to(dtype), gt.to(dtype)
    pred[:, 10:] = pred[:, :10]                       # every prediction twice
    gt = torch.cat([gt, gt[:20]])                     # twenty target points twice
    cells = torch.cat([cells, cells[:20]])
    compiled = losses._nearest_pairs(pred, gt, cells)
    reference = losses._nearest_pairs_torch(pred, gt, cells)
    for got, want in zip(compiled, reference):
        assert got.dtype == torch.long and torch.equal(got, want)
    assert (compiled[0] < 10).all()                   # the first of two equal predictions


def test_density_smooth_l1_beta_one_by_hand():
    pred = torch.tensor([0.0, 1.0, 5.0, -2.0, 0.25], dtype=torch.float64)
    target = torch.tensor([0.5, 1.0, 1.0, 0.5, 1.25], dtype=torch.float64)
    # |d| = 0.5, 0, 4, 2.5, 1.0 -> 0.5*0.25, 0, 4-0.5, 2.5-0.5, 1.0-0.5 (|d| = beta is on the linear side,
    # where both branches agree: 0.5).
    want = (0.125 + 0.0 + 3.5 + 2.0 + 0.5) / 5
    assert density_loss(pred, target).item() == pytest.approx(want, rel=1e-12)


def test_bevmae_loss_is_weighted_sum():
    """get_training_loss = W_COORD * chamfer + W_DENSITY * smooth_l1 (the weights BEVMAE reads from MODEL.LOSS)."""
    from pcdet_bevmae.models.bevmae import BEVMAE

    model = BEVMAE.__new__(BEVMAE)  # only the loss: skip building the network
    torch.nn.Module.__init__(model)
    model.w_coord, model.w_density = 2.0, 0.5
    pred, gt, cells = ragged_case([3, 1, 4], 20, seed=11)
    pred_density = torch.tensor([0.2, 3.0, 1.0], dtype=torch.float64)
    target_density = torch.tensor([1.0, 1.0, 1.5], dtype=torch.float64)
    batch = {"bevmae_pred_points": pred, "bev_mask_points": gt, "bev_mask_point_cell": cells.int(),
             "bevmae_pred_density": pred_density, "bev_mask_density": target_density,
             "bevmae_zero": torch.zeros((), dtype=torch.float64)}
    loss, tb, _ = model.get_training_loss(batch)
    chamfer = brute_chamfer(pred, gt, cells).item()
    d = (pred_density - target_density).abs().numpy()
    smooth = float(np.mean(np.where(d < 1, 0.5 * d ** 2, d - 0.5)))
    assert loss.item() == pytest.approx(2.0 * chamfer + 0.5 * smooth, rel=1e-10)
    assert tb["loss_coord"] == pytest.approx(chamfer, rel=1e-10)
    assert tb["loss_density"] == pytest.approx(smooth, rel=1e-10)
    assert tb["num_masked_cells"] == 3 and tb["num_target_points"] == len(gt)


def test_parameters_zero_is_zero_and_reaches_every_parameter():
    from pcdet_bevmae.models.losses import parameters_zero

    module = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1, bias=False))
    zero = parameters_zero(module)
    zero.backward()
    assert zero.item() == 0.0
    grads = [p.grad for p in module.parameters()]
    assert len(grads) == 5 and all(g is not None and bool((g == 0).all()) for g in grads)
