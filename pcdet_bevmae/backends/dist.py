"""torch.distributed set-up for the `none`, `pytorch` (torchrun) and `slurm` launchers."""
import os
import subprocess
from datetime import timedelta

import torch
import torch.distributed as dist


def _backend():
    return "nccl" if torch.cuda.is_available() else "gloo"


def init_dist_pytorch(local_rank=None, timeout_s=1800):
    """torchrun sets RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR and MASTER_PORT."""
    local_rank = int(os.environ.get("LOCAL_RANK", local_rank or 0))
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
    dist.init_process_group(backend=_backend(), timeout=timedelta(seconds=timeout_s))
    return dist.get_world_size(), dist.get_rank(), local_rank


def init_dist_slurm(tcp_port, timeout_s=1800):
    proc_id = int(os.environ["SLURM_PROCID"])
    ntasks = int(os.environ["SLURM_NTASKS"])
    node_list = os.environ["SLURM_NODELIST"]
    first_host = subprocess.getoutput(f"scontrol show hostname {node_list} | head -n1").strip()
    os.environ.setdefault("MASTER_PORT", str(tcp_port))
    os.environ.setdefault("MASTER_ADDR", first_host)
    os.environ["WORLD_SIZE"] = str(ntasks)
    os.environ["RANK"] = str(proc_id)
    local_rank = int(os.environ.get("SLURM_LOCALID", proc_id % max(torch.cuda.device_count(), 1)))
    os.environ["LOCAL_RANK"] = str(local_rank)
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
    dist.init_process_group(backend=_backend(), timeout=timedelta(seconds=timeout_s))
    return dist.get_world_size(), dist.get_rank(), local_rank


def init_distributed(launcher, tcp_port=18888, local_rank=None, timeout_s=1800):
    """Returns (world_size, rank, local_rank); the world size is the real one across all nodes.

    `timeout_s` bounds every collective: if a rank dies, the others fail with an error after at most that long
    (torchrun and `srun --kill-on-bad-exit=1` end them sooner)."""
    if launcher == "none":
        return 1, 0, 0
    if launcher == "pytorch":
        return init_dist_pytorch(local_rank, timeout_s)
    if launcher == "slurm":
        return init_dist_slurm(tcp_port, timeout_s)
    raise ValueError(f"--launcher {launcher!r}: use none, pytorch or slurm")


def is_distributed():
    """The one test of whether this process is one rank of a running torch.distributed job."""
    return dist.is_available() and dist.is_initialized()


def world_size():
    """The number of ranks (1 without distribution)."""
    return dist.get_world_size() if is_distributed() else 1


def all_reduce_sum_(tensor):
    """Sum `tensor` over all ranks in place (unchanged without distribution); returns it."""
    if is_distributed():
        dist.all_reduce(tensor)
    return tensor


def max_parameter_spread(model):
    """Largest difference of any parameter element between ranks (0.0 when replicas are in sync)."""
    flat = torch.cat([p.detach().reshape(-1).float() for p in model.parameters()])
    high, low = flat.clone(), flat.clone()
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    return float((high - low).max())


def flagged_ranks(flag, device):
    """The ranks on which `flag` is true, the same list on every rank (one all-reduce when distributed).

    Every decision that changes what the ranks do next (skip a step, stop the run) goes through this, so all
    ranks take it together and the collectives that follow still pair up."""
    return flags_by_rank([flag], device)[0]


def flags_by_rank(flags, device):
    """For each of several flags, the ranks on which it is true: one all-reduce for all of them."""
    if not is_distributed():
        return [[0] if flag else [] for flag in flags]
    votes = torch.zeros(len(flags), dist.get_world_size(), dtype=torch.float32, device=device)
    votes[:, dist.get_rank()] = torch.tensor([float(bool(f)) for f in flags], device=device)
    all_reduce_sum_(votes)
    return [[rank for rank, vote in enumerate(row) if vote > 0] for row in votes.tolist()]


def barrier():
    """Every rank waits here for all the others (nothing without distribution)."""
    if not is_distributed():
        return
    if dist.get_backend() == "nccl":
        dist.barrier(device_ids=[torch.cuda.current_device()])
    else:
        dist.barrier()


def sum_over_ranks(values, device):
    """Element-wise sum of a list of numbers over all ranks (the list itself without distribution)."""
    if not is_distributed():
        return list(values)
    return all_reduce_sum_(torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)).tolist()


def gather_objects(obj):
    """[obj of rank 0, obj of rank 1, ...] on every rank ([obj] without distribution). For rare paths only
    (an error message, a checkpoint's random states), as it pickles."""
    if not is_distributed():
        return [obj]
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, obj)
    return out
