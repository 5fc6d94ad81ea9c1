"""Mid-epoch checkpoints and stop signals, in this process: the sampler's position, the checkpoint files, the
random states, the vote, and a tiny train_model stopped inside an epoch and resumed in a fresh model, bit-equal to
the uninterrupted run.

The runs of tools/train.py (kill -9 and resume, SIGTERM to one of two ranks, torchrun restarting a killed
worker): test_preemption_runs.py; tools/scripts/slurm_train.sh: test_slurm_train.py."""
import logging
import os
import random
import signal

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, DistributedSampler

from pcdet_bevmae.datasets import EpochDistributedSampler
from pcdet_bevmae.engine import trainer
from pcdet_bevmae.checkpoints.files import (
    checkpoint_files, find_resume_checkpoint, load_checkpoint, mid_epoch_files, prune_mid_epoch, save_checkpoint,
)
from pcdet_bevmae.engine.midepoch import Position, rng_state, set_rng_state
from pcdet_bevmae.engine.preemption import RESTART_EXIT_CODE, Keeper, Preempted, StopSignals, parse_signals


class Items(torch.utils.data.Dataset):
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n


def rank_lists(n, world, shuffle=True, seed=3, epoch=2):
    out = []
    for rank in range(world):
        sampler = EpochDistributedSampler(Items(n), num_replicas=world, rank=rank, shuffle=shuffle, seed=seed)
        sampler.set_epoch(epoch)
        out.append(sampler)
    return out


@pytest.mark.parametrize("n, world, shuffle", [(12, 2, True), (7, 3, True), (2, 5, True), (9, 1, False)])
def test_the_sampler_keeps_distributed_samplers_order(n, world, shuffle):
    for rank, sampler in enumerate(rank_lists(n, world, shuffle)):
        torch_sampler = DistributedSampler(Items(n), num_replicas=world, rank=rank, shuffle=shuffle, seed=3)
        torch_sampler.set_epoch(2)
        assert list(sampler) == [(2, i) for i in torch_sampler] and len(sampler) == len(torch_sampler)


def test_a_resumed_epoch_reads_on_from_its_position_and_only_in_that_epoch():
    samplers = rank_lists(11, 2)
    full = [[i for _, i in s] for s in samplers]
    positions = [s.position(consumed=4) for s in samplers]
    assert all(torch.equal(p["order"], positions[0]["order"]) for p in positions)  # every rank's row, everywhere
    for rank, position in enumerate(positions):
        fresh = rank_lists(11, 2, epoch=0)[rank]
        fresh.resume(position)
        fresh.set_epoch(2)
        assert [i for _, i in fresh] == full[rank][4:] and len(fresh) == len(full[rank]) - 4
        again = fresh.position(consumed=1)        # a later checkpoint of the resumed epoch: the same order, on
        assert torch.equal(again["order"], position["order"]) and again["consumed"] == 5
        fresh.set_epoch(3)
        assert len(fresh) == 6 and [e for e, _ in fresh] == [3] * 6


@pytest.mark.parametrize("new_world", [1, 3])
def test_another_world_size_reads_each_unread_sample_once(new_world):
    samplers = rank_lists(11, 2)
    read = {i for s in samplers for _, i in list(s)[:3]}
    position = samplers[0].position(consumed=3)
    rest = []
    for rank in range(new_world):
        sampler = EpochDistributedSampler(Items(11), num_replicas=new_world, rank=rank, shuffle=True, seed=3)
        sampler.resume(position)
        sampler.set_epoch(2)
        rest += [i for _, i in sampler]
    assert set(rest) == set(range(11)) - read and len(set(rest)) == 11 - len(read)
    assert len(rest) - len(set(rest)) < new_world      # only the padding repeats
    with pytest.raises(ValueError, match="12"):
        EpochDistributedSampler(Items(12), num_replicas=1, rank=0).resume(position)


def test_mid_epoch_files_are_found_ordered_pruned_and_weighed_against_epoch_files(tmp_path, caplog):
    def write(name, epoch, it):
        save_checkpoint({"epoch": epoch, "it": it, "model_state": {"w": torch.ones(1)}}, tmp_path / name)
        return str(tmp_path / name)

    write("checkpoint_epoch_1.pth", 1, 10)
    for it in (12, 15, 18):
        write(f"checkpoint_iter_{it}.pth", 1, it)
    (tmp_path / ".checkpoint_iter_21.pth.abc.tmp").write_bytes(b"x")
    names = [os.path.basename(p) for p in mid_epoch_files(tmp_path)]
    assert names == [f"checkpoint_iter_{n}.pth" for n in (18, 15, 12)]
    assert [os.path.basename(p) for p in checkpoint_files(tmp_path)] == ["checkpoint_epoch_1.pth"]
    assert find_resume_checkpoint(tmp_path)[0] == str(tmp_path / "checkpoint_iter_18.pth")
    with open(tmp_path / "checkpoint_iter_18.pth", "r+b") as f:     # the newest does not load: the one before
        f.truncate(50)
    with caplog.at_level(logging.WARNING):
        assert find_resume_checkpoint(tmp_path)[0] == str(tmp_path / "checkpoint_iter_15.pth")
    assert any("checkpoint_iter_18.pth" in r.getMessage() for r in caplog.records)
    epoch2 = write("checkpoint_epoch_2.pth", 2, 20)
    assert find_resume_checkpoint(tmp_path)[0] == epoch2        # the epoch end is further on
    write("checkpoint_iter_20.pth", 2, 20)
    assert find_resume_checkpoint(tmp_path)[0] == epoch2        # a tie: the epoch file

    assert [os.path.basename(p) for p in prune_mid_epoch(tmp_path, max_keep=3)] == ["checkpoint_iter_12.pth"]
    removed = prune_mid_epoch(tmp_path, max_keep=3, up_to_it=18)
    assert sorted(os.path.basename(p) for p in removed) == ["checkpoint_iter_15.pth", "checkpoint_iter_18.pth"]
    assert [os.path.basename(p) for p in mid_epoch_files(tmp_path)] == ["checkpoint_iter_20.pth"]
    assert len(checkpoint_files(tmp_path)) == 2


def test_random_states_survive_a_weights_only_checkpoint(tmp_path):
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    np.random.normal()                                          # a cached gaussian in numpy's state
    save_checkpoint({"model_state": {}, "rng": rng_state()}, tmp_path / "c.pth")
    want = (random.random(), np.random.normal(), np.random.rand(3).tolist(), torch.rand(3).tolist())
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    set_rng_state(load_checkpoint(tmp_path / "c.pth")["rng"])
    assert (random.random(), np.random.normal(), np.random.rand(3).tolist(), torch.rand(3).tolist()) == want


def test_stop_signals_are_noted_and_given_back():
    assert parse_signals("SIGTERM,usr1") == (signal.SIGTERM, signal.SIGUSR1) and parse_signals("none") == ()
    with pytest.raises(ValueError, match="SIGKILL"):
        parse_signals("SIGKILL")
    before = signal.getsignal(signal.SIGUSR1)
    signals = StopSignals(parse_signals("SIGUSR1")).install()
    try:
        assert not signals.pending
        os.kill(os.getpid(), signal.SIGUSR1)
        assert signals.pending and signals.received == ["SIGUSR1"]
    finally:
        signals.uninstall()
    assert signal.getsignal(signal.SIGUSR1) is before
    assert RESTART_EXIT_CODE == 75


def test_the_keeper_saves_by_iterations_and_by_rank_zeros_clock_and_stops_on_a_signal():
    now = [0.0]
    keeper = Keeper(StopSignals((signal.SIGUSR1,)), every_iters=4, every_seconds=60, clock=lambda: now[0])
    assert keeper.vote(3, "cpu", 0) == ([], False) and keeper.vote(4, "cpu", 0) == ([], True)
    assert keeper.vote(4, "cpu", 0, epoch_end_saves=True) == ([], False)   # the epoch file is written there
    now[0] = 61.0
    assert keeper.vote(5, "cpu", 0) == ([], True) and keeper.vote(5, "cpu", 1) == ([], False)
    keeper.saved()
    assert keeper.vote(5, "cpu", 0) == ([], False)
    keeper.signals.received.append("SIGUSR1")
    assert keeper.vote(6, "cpu", 0) == ([0], True)
    assert not Keeper().active and Keeper().vote(8, "cpu", 0) == ([], False)


# ------------------------------------------------------------------------- train_model stopped and resumed

class StopAt(Keeper):
    """Stops the run after iteration `it` as a signal would (and checkpoints every `every_iters`)."""

    def __init__(self, it, **kwargs):
        super().__init__(**kwargs)
        self.stop_it = it

    def vote(self, it, device, rank, epoch_end_saves=False):
        if it == self.stop_it:
            self.signals.received.append("SIGTERM")
        return super().vote(it, device, rank, epoch_end_saves)


def tiny_run(ckpt_dir, masks, keeper=None, resume_from=None, epochs=2):
    """train_model over 5 one-scan batches an epoch of a tiny BEV-MAE (adam_onecycle); with `resume_from`, a
    fresh model, optimizer and loader resumed from that checkpoint as tools/train.py does."""
    from conftest import make_tiny_cfg
    from pcdet_bevmae.datasets.dataset import collate_batch
    from pcdet_bevmae.checkpoints.files import load_model_state
    from pcdet_bevmae.engine.optimization import build_optimizer, build_scheduler
    from test_models import ListDataset, build_model, random_scans

    cfg = make_tiny_cfg()
    dataset = ListDataset(cfg, random_scans(5, seed=2))
    dataset.seed = 4
    sampler = EpochDistributedSampler(dataset, num_replicas=1, rank=0, shuffle=True, seed=4)
    loader = DataLoader(dataset, batch_size=1, sampler=sampler, collate_fn=collate_batch)
    model = build_model(cfg, dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    start_epoch = start_iter = 0
    position = None
    if resume_from is not None:
        state = load_checkpoint(resume_from)
        load_model_state(model, state["model_state"])
        optimizer.load_state_dict(state["optimizer_state"])
        start_epoch, start_iter, position = state["epoch"], state["it"], Position.of(state)
    scheduler, _ = build_scheduler(optimizer, len(loader), epochs, start_epoch - 1, cfg.OPTIMIZATION)
    record = trainer.load_data_to_device

    def recording(batch, *args, **kwargs):
        masks.append(batch["bev_mask_cells"].tolist())
        return record(batch, *args, **kwargs)
    trainer.load_data_to_device = recording
    try:
        trainer.train_model(model, optimizer, loader, sampler, scheduler, cfg.OPTIMIZATION, "cpu", start_epoch, epochs,
                            start_iter, 0, None, ckpt_dir, logging.getLogger("test"), show_bar=False, cfg=cfg,
                            keeper=keeper, position=position)
    finally:
        trainer.load_data_to_device = record
    return model, optimizer


def test_a_run_stopped_inside_an_epoch_resumes_as_the_uninterrupted_one(tmp_path, one_thread):
    """2 epochs of 5 iterations; stopped after iteration 7 (epoch 2, iteration 2), the checkpoint written there
    (checkpoint_iter_7.pth) resumes in a fresh model: the weights, the optimizer state, the lr, the masks of
    iterations 8-10 and the random states at the end equal those of the run that was not stopped."""
    from test_resume import assert_same_state

    random.seed(5), np.random.seed(5)
    straight_masks = []
    model, optimizer = tiny_run(tmp_path / "straight", straight_masks)
    want_rng = rng_state()

    random.seed(5), np.random.seed(5)
    with pytest.raises(Preempted) as stop:
        tiny_run(tmp_path / "stopped", [], keeper=StopAt(7, signals=StopSignals((signal.SIGTERM,)), every_iters=3))
    assert stop.value.path == str(tmp_path / "stopped" / "checkpoint_iter_7.pth") and stop.value.ranks == [0]
    # the file of iteration 3 went with the epoch-1 checkpoint; iteration 6 and the stop's 7 remain
    names = sorted(p.name for p in (tmp_path / "stopped").iterdir())
    assert names == ["checkpoint_epoch_1.pth", "checkpoint_iter_6.pth", "checkpoint_iter_7.pth"]
    state = load_checkpoint(stop.value.path)
    assert (state["epoch"], state["it"], state["resume_state"]["epoch_iter"]) == (1, 7, 2)
    assert find_resume_checkpoint(tmp_path / "stopped")[0] == stop.value.path

    random.seed(9), np.random.seed(9)                           # scrambled: the checkpoint restores them
    resumed_masks = []
    got_model, got_optimizer = tiny_run(tmp_path / "stopped", resumed_masks, resume_from=stop.value.path)
    assert_same_state(got_model.state_dict(), model.state_dict(), "model")
    assert_same_state(got_optimizer.state_dict(), optimizer.state_dict(), "optimizer")
    assert got_optimizer.param_groups[0]["lr"] == optimizer.param_groups[0]["lr"]
    assert len(straight_masks) == 10 and resumed_masks == straight_masks[7:]
    assert_same_state(rng_state(), want_rng, "random states")
    assert not mid_epoch_files(tmp_path / "stopped")            # superseded by checkpoint_epoch_2.pth


def test_a_stop_at_an_epoch_end_uses_its_checkpoint_and_one_in_the_last_iteration_lets_the_run_finish(tmp_path,
                                                                                                     one_thread):
    """Stopped after iteration 5, the last of epoch 1: the epoch finishes and its checkpoint is the one the stop
    names (no mid-epoch file). Stopped after iteration 10, the last of the run: the run simply ends."""
    from test_resume import assert_same_state

    with pytest.raises(Preempted) as stop:
        tiny_run(tmp_path / "a", [], keeper=StopAt(5, signals=StopSignals((signal.SIGTERM,))))
    assert stop.value.path == tmp_path / "a" / "checkpoint_epoch_1.pth"
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["checkpoint_epoch_1.pth"]
    model, _ = tiny_run(tmp_path / "b", [], keeper=StopAt(10, signals=StopSignals((signal.SIGTERM,))))
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]
    resumed, _ = tiny_run(tmp_path / "a", [], resume_from=stop.value.path)
    assert_same_state(resumed.state_dict(), model.state_dict(), "model")
