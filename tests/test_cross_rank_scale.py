"""BEVMAE's multi-rank loss scale, exactly: two gloo ranks with unequal masked-cell counts (3 and 9 cells) take,
through DDP's gradient averaging, the gradients of one process over the union of their cells, to 1e-10 in
float64. Without `_cross_rank_scale` the ranks' per-cell means would be averaged with equal weights, and the
gradients differ by far more than that."""
import os

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from pcdet_bevmae.models.bevmae import BEVMAE

CELLS = (3, 9)          # masked cells per rank: deliberately unequal
PRED_POINTS = 4
FEATURES = 6


class LossHead(torch.nn.Module):
    """Predictions for each masked cell from its features, scored by BEVMAE's own training loss (Chamfer +
    density, each scaled by `_cross_rank_scale`)."""
    w_coord, w_density = 1.0, 0.5
    get_training_loss = BEVMAE.get_training_loss
    _cross_rank_scale = staticmethod(BEVMAE._cross_rank_scale)

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.coord = torch.nn.Linear(FEATURES, PRED_POINTS * 3).double()
        self.density = torch.nn.Linear(FEATURES, 1).double()

    def forward(self, batch):
        feats = batch["features"]
        batch = dict(batch, bevmae_pred_points=self.coord(feats).view(len(feats), PRED_POINTS, 3),
                     bevmae_pred_density=self.density(feats).squeeze(1),
                     bevmae_zero=sum(p.sum() for p in self.parameters()) * 0.0)
        return self.get_training_loss(batch)[0]


def cells_of(rank):
    """Rank `rank`'s masked cells: features, target points (1 to 5 per cell), their cells and densities."""
    gen = torch.Generator().manual_seed(100 + rank)
    counts = torch.randint(1, 6, (CELLS[rank],), generator=gen)
    return {"features": torch.randn(CELLS[rank], FEATURES, generator=gen, dtype=torch.float64),
            "bev_mask_points": torch.randn(int(counts.sum()), 3, generator=gen, dtype=torch.float64),
            "bev_mask_point_cell": torch.repeat_interleave(torch.arange(CELLS[rank]), counts),
            "bev_mask_density": torch.rand(CELLS[rank], generator=gen, dtype=torch.float64)}


def union():
    parts = [cells_of(rank) for rank in range(len(CELLS))]
    offsets = [0, CELLS[0]]
    return {key: torch.cat([p[key] + (offsets[i] if key == "bev_mask_point_cell" else 0)
                            for i, p in enumerate(parts)]) for key in parts[0]}


def gradients(model, batch):
    model.zero_grad()
    model(batch).backward()
    return {k: p.grad.clone() for k, p in model.named_parameters()}


def _worker(rank, port, out_file):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    torch.set_num_threads(1)
    model = torch.nn.parallel.DistributedDataParallel(LossHead())
    grads = gradients(model, cells_of(rank))
    if rank == 0:
        torch.save({k.removeprefix("module."): g for k, g in grads.items()}, out_file)
    dist.barrier()  # both ranks done with their collectives: gloo can abort if one tears down first
    dist.destroy_process_group()


def test_two_rank_gradients_equal_one_process_over_the_union(tmp_path, free_port):
    out_file = tmp_path / "grads.pt"
    mp.spawn(_worker, args=(free_port, str(out_file)), nprocs=2, join=True)
    two_ranks = torch.load(out_file, weights_only=True)
    reference = gradients(LossHead(), union())
    assert two_ranks.keys() == reference.keys()
    for key, grad in reference.items():
        assert grad.dtype == torch.float64 and grad.abs().max() > 1e-3
        assert (two_ranks[key] - grad).abs().max() < 1e-10, key
