"""The fine-tuning probe (`tools/probe.py --finetune`): intervals, batch order, the encoder's training, and a
reduced sweep and ablation run through the command line (a smoke test of the machinery, not of the result).

Expected values are worked out by hand in the comments.
"""
import json
import math

import numpy as np
import pytest
import torch
from conftest import REPO
from easydict import EasyDict
from test_probe import PROBE_RANGE, _demo_cfg, tiny_scenes  # noqa: F401  (fixture)

from pcdet_bevmae.probe import ablation_table, finetune, stats, study, sweep_tables

DEMO_CFG = str(REPO / "cfgs" / "demo" / "bevmae_demo.yaml")


# ----------------------------------------------------------------------------- intervals

def test_paired_interval_by_hand():
    # Differences 0.1, 0.2, 0.3: mean 0.2, sd sqrt((0.01 + 0 + 0.01) / 2) = 0.1; t_{0.975, 2} = 4.3027, so the
    # half-width is 4.3027 * 0.1 / sqrt(3) = 0.248417.
    mean, sd, low, high = stats.paired_interval([0.5, 0.6, 0.7], [0.4, 0.4, 0.4])
    assert mean == pytest.approx(0.2) and sd == pytest.approx(0.1)
    assert low == pytest.approx(0.2 - 0.248417, abs=1e-5) and high == pytest.approx(0.2 + 0.248417, abs=1e-5)
    # Five seeds, differences 1, 2, 3, 4, 5: mean 3, sd sqrt(10 / 4) = 1.5811; t_{0.975, 4} = 2.7764,
    # half-width 2.7764 * 1.5811 / sqrt(5) = 1.9632.
    mean, sd, low, high = stats.paired_interval([2, 3, 4, 5, 6], [1, 1, 1, 1, 1])
    assert (mean, round(sd, 4)) == (3.0, 1.5811)
    assert (round(low, 3), round(high, 3)) == (1.037, 4.963)
    # Pairing matters: the same values unpaired would not give a zero-width interval.
    mean, sd, low, high = stats.paired_interval([0.3, 0.5, 0.7], [0.2, 0.4, 0.6])
    assert sd == pytest.approx(0.0, abs=1e-12) and low == pytest.approx(0.1) and high == pytest.approx(0.1)
    with pytest.raises(ValueError):
        stats.paired_interval([1, 2], [1, 2, 3])
    assert math.isnan(stats.mean_interval([0.4])[2])


def test_t_quantiles_match_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    for df in range(1, 41):
        assert stats.t975(df) == pytest.approx(scipy_stats.t.ppf(0.975, df), rel=1e-3)


# ----------------------------------------------------------------------------- batch order

def test_batch_order_is_a_function_of_the_seed():
    a = finetune.batch_order(5, 2, steps=7, seed=3)
    assert a == finetune.batch_order(5, 2, steps=7, seed=3)
    assert a != finetune.batch_order(5, 2, steps=7, seed=4)
    assert len(a) == 7 and all(len(b) == 2 for b in a)
    flat = [i for b in a for i in b]
    assert sorted(flat[:5]) == [0, 1, 2, 3, 4]  # the first pass holds every frame once
    assert finetune.batch_order(2, 4, steps=3, seed=0)[0] in ([0, 1], [1, 0])  # batch capped at the frames


# ----------------------------------------------------------------------------- frames drawn per seed

def test_drawn_frames_are_a_function_of_the_seed_and_nest():
    for seed in range(6):
        draws = [study.drawn_frames(32, n, seed) for n in (2, 4, 8, 16, 32)]
        for small, large in zip(draws, draws[1:]):
            assert set(small) < set(large)                          # a seed's 2 frames are among its 4, ...
        assert [len(d) for d in draws] == [2, 4, 8, 16, 32] and draws[-1] == list(range(32))
        assert all(d == sorted(set(d)) and 0 <= d[0] and d[-1] < 32 for d in draws)
        assert study.drawn_frames(32, 4, seed) == draws[1]
    assert len({tuple(study.drawn_frames(32, 4, seed)) for seed in range(6)}) == 6  # seeds draw other frames
    assert study.drawn_frames(3, 5, 0) == [0, 1, 2] and study.drawn_frames(3, None, 0) == [0, 1, 2]


def test_drawn_frames_reach_both_inits_and_differ_by_seed(tiny_scenes, one_thread):  # noqa: F811
    setup = study.FinetuneSetup(_demo_cfg(tiny_scenes), tiny_scenes, _ft_opts(draw_frames=True, steps=1), [1, 2])
    pool = setup.setups[None].train
    ids = [pool.frame_id(k) for k in range(len(pool))]
    assert len(ids) >= 2 and list(setup.setups) == [None]           # one pool of frames, every point drawn from it
    seen = {}
    for seed in (0, 1, 2, 3):
        one = setup.run(1, seed)["train_frame_ids"]
        assert one == [ids[study.drawn_frames(len(ids), 1, seed)[0]]]
        assert setup.run(1, seed)["train_frame_ids"] == one          # and the same again (the other init)
        assert set(one) <= set(setup.run(2, seed)["train_frame_ids"])
        seen[seed] = one
    assert len({tuple(v) for v in seen.values()}) > 1


# ----------------------------------------------------------------------------- the encoder trains

def _ft_opts(**kw):
    base = dict(classes=None, train_frames=2, val_frames=2, val_data=None, min_radius=1, min_points=1,
                lr=1e-3, encoder_lr=1e-4, batch_size=2, hidden=8, no_offset=False, top_k=10, steps=2,
                warmup_steps=0, grad_clip=10.0)
    base.update(kw)
    return EasyDict(base)


def _setup(tiny_scenes, **kw):  # noqa: F811
    return study.FinetuneSetup(_demo_cfg(tiny_scenes), tiny_scenes, _ft_opts(**kw), [2])


def test_encoder_receives_gradients_with_its_own_lr(tiny_scenes, one_thread):  # noqa: F811
    setup = _setup(tiny_scenes)
    inner = setup.setups[2]
    modules = finetune.build_trainable_encoder(setup.cfg, inner.train.dataset, seed=0)
    net = finetune.FinetuneNet(modules, finetune.ProbeHead(256, 3, hidden=8))
    groups = finetune.param_groups(net, lr=1e-3, encoder_lr=1e-4)
    assert [g["name"] for g in groups] == ["head", "encoder"] and [g["lr"] for g in groups] == [1e-3, 1e-4]
    names = {id(p): n for n, p in net.named_parameters()}
    assert all(names[id(p)].startswith("encoder.") for p in groups[1]["params"])
    assert sum(p.numel() for p in groups[1]["params"]) > 100_000  # the sparse backbone is in it

    net.train()
    logits, _, _ = net(setup.train_samples[2].batch([0, 1]))
    logits.sum().backward()
    conv_input = [p for n, p in net.named_parameters() if n.startswith("encoder.1.") and p.dim() > 1][0]
    assert conv_input.grad is not None and conv_input.grad.abs().sum() > 0

    # One run changes the encoder's weights from the checkpoint's; a warm-up that covers every step does not.
    before = {k: v.clone() for k, v in net.encoder.state_dict().items() if "running" not in k and "num_batches"
              not in k}
    finetune.finetune_once(modules, setup.train_samples[2], inner.train_targets, setup.val_samples,
                           inner.val_truths, inner.grid, inner.class_names, 0, _ft_opts(steps=2))
    after = net.encoder.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before), "fine-tuning left the encoder as it was"

    modules = finetune.build_trainable_encoder(setup.cfg, inner.train.dataset, seed=0)
    before = {k: v.clone() for k, v in torch.nn.ModuleList(modules).state_dict().items()
              if "running" not in k and "num_batches" not in k}
    finetune.finetune_once(modules, setup.train_samples[2], inner.train_targets, setup.val_samples,
                           inner.val_truths, inner.grid, inner.class_names, 0, _ft_opts(steps=2, warmup_steps=2))
    after = torch.nn.ModuleList(modules).state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "head-only warm-up changed encoder weights"


def test_both_inits_see_the_same_batches(tiny_scenes, tmp_path, monkeypatch, one_thread):  # noqa: F811
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint

    setup = _setup(tiny_scenes)
    ckpt = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(finetune.build_probe_model(setup.cfg, setup.setups[2].train.dataset,
                                                                 seed=5)), ckpt)
    seen = []
    original = finetune.Samples.batch

    def recording(self, idx):
        seen.append((id(self), list(idx)))
        return original(self, idx)

    monkeypatch.setattr(finetune.Samples, "batch", recording)
    runs = {}
    for label, path in (("pretrained", str(ckpt)), ("random", None)):
        seen.clear()
        runs[label] = setup.run(2, seed=1, ckpt=path)
        runs[label + "_batches"] = list(seen)
    assert runs["pretrained_batches"] == runs["random_batches"]
    assert runs["pretrained"]["train_frame_ids"] == runs["random"]["train_frame_ids"]


# ----------------------------------------------------------------------------- the command line

def test_finetune_sweep_smoke(tiny_scenes, tmp_path, capsys, one_thread):  # noqa: F811
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
    from pcdet_bevmae.probe import cli

    setup = _setup(tiny_scenes)
    ckpt = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(finetune.build_probe_model(setup.cfg, setup.setups[2].train.dataset,
                                                                 seed=5)), ckpt)
    common = ["--cfg_file", DEMO_CFG, "--data", str(tiny_scenes), "--finetune", "--seeds", "2", "--steps", "2",
              "--batch_size", "2", "--hidden", "8"]
    tail = ["--set", "DATA_CONFIG.POINT_CLOUD_RANGE", str(PROBE_RANGE)]
    cli.main(common + ["--compare", str(ckpt), "--train_frames", "1,2", "--json", str(tmp_path / "sweep.json"),
                       "--plot", str(tmp_path / "sweep.png")] + tail)
    out = capsys.readouterr().out
    assert "difference [95 % CI]" in out
    payload = json.loads((tmp_path / "sweep.json").read_text())
    assert len(payload["runs"]) == 2 * 2 * 2 and [s["train_frames"] for s in
                                                  payload["summary"]["box_map"]["paired"]] == [1, 2]
    assert len({tuple(r["train_frame_ids"]) for r in payload["runs"] if r["point"] == 1}) == 1
    assert (tmp_path / "sweep.png").read_bytes()[:4] == b"\x89PNG"

    for init in ("random", "pretrained"):  # the two inits in separate processes, joined by --report
        cli.main(common + ["--compare", str(ckpt), "--train_frames", "1,2", "--inits", init,
                           "--json", str(tmp_path / f"{init}.json")] + tail)
        assert {r["init"] for r in json.loads((tmp_path / f"{init}.json").read_text())["runs"]} == {init}
    from pcdet_bevmae.probe.report import report_runs
    _, joined = report_runs([tmp_path / "random.json", tmp_path / "pretrained.json"])
    def scores(runs):
        return {(r["init"], r["point"], r["seed"]): r["probe_map"] for r in runs}
    assert scores(joined["runs"]) == scores(payload["runs"])        # as when both ran in one process
    assert json.dumps(joined["summary"], sort_keys=True) == json.dumps(payload["summary"], sort_keys=True)  # NaN too

    cli.main(common + ["--random", "--train_frames", "2", "--json", str(tmp_path / "abl.json"),
                       "--variant", "full", DEMO_CFG, str(ckpt), "--variant", "no_token",
                       str(REPO / "cfgs" / "demo" / "ablations" / "no_token.yaml"), str(ckpt)] + tail)
    out = capsys.readouterr().out
    assert "point token on - off" in out and "pre-training (full) - none" in out
    payload = json.loads((tmp_path / "abl.json").read_text())
    assert sorted({r["variant"] for r in payload["runs"]}) == ["full", "no_token", "random"]

    with pytest.raises(SystemExit):  # a list of points is for --finetune only
        cli.main(["--cfg_file", DEMO_CFG, "--data", str(tiny_scenes), "--random", "--train_frames", "1,2"] + tail)


DEMO_ABLATION_DIFF = {  # file of cfgs/demo/ablations/ -> every value that differs from the default demo config
    "no_token": {"MODEL.VFE.POINT_TOKEN": False},
    "coord_norm": {"DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking].COORD_TARGET": "normalized"},
    "coord_abs": {"DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking].COORD_TARGET": "absolute"},
    "density": {"MODEL.LOSS.W_DENSITY": 1.0},
    "ratio_0.5": {"DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking].MASK_RATIO": 0.5},
    "ratio_0.9": {"DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking].MASK_RATIO": 0.9},
}


@pytest.mark.parametrize("name", sorted(DEMO_ABLATION_DIFF) + ["voxel_masking"])
def test_demo_ablations_are_the_default_with_one_switch(name):
    """make probe-ablations: `full` is the shipped default (cfgs/demo/bevmae_demo.yaml); each variant changes
    one switch of it, checked key by key once both are loaded and validated."""
    import argparse

    from pcdet_bevmae.config import to_plain
    from pcdet_bevmae.probe.cli import load_cfg
    from test_ablations import ABSENT, flatten

    def flat(path):
        return flatten(to_plain(load_cfg(argparse.Namespace(cfg_file=str(path), set_cfgs=None))))

    base = flat(DEMO_CFG)
    got = flat(REPO / "cfgs" / "demo" / "ablations" / f"{name}.yaml")
    diff = {k: got.get(k, ABSENT) for k in set(base) | set(got) if base.get(k, ABSENT) != got.get(k, ABSENT)}
    if name == "voxel_masking":  # the masking strategy: the VoxelMAE model and its step replace BEV-MAE's
        assert diff["MODEL.NAME"] == "VoxelMAE" and diff["DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking].NAME"] == ABSENT
        assert diff["DATA_CONFIG.DATA_PROCESSOR[voxel_mae_masking].COORD_TARGET"] == "isotropic"
        assert diff["DATA_CONFIG.DATA_PROCESSOR[voxel_mae_masking].MASK_RATIO"] == 0.7
        assert not [k for k in diff if not k.startswith(("MODEL.", "DATA_CONFIG.DATA_PROCESSOR[b", "DATA_CONFIG.DATA_PROCESSOR[v"))]
    else:
        assert diff == DEMO_ABLATION_DIFF[name]


def test_the_paper_comparisons_name_demo_ablations():
    names = {"full"} | set(DEMO_ABLATION_DIFF) | {"voxel_masking"}
    rows = ablation_table.paper_comparisons()
    assert {a[1] for a in rows} | {a[2] for a in rows} == names | {"random"}


@pytest.mark.parametrize("favoured", ["a", "b"])
def test_the_ablation_table_reads_each_paper_row_in_the_papers_direction(favoured):
    """Every paper row has a above b (BEV-MAE's Tables 4, 6, 7). Runs in which every row's a beats its b by the
    same margin at each seed agree with each of them, with an interval that excludes 0; b beating a is opposite."""
    ranks = {"density": 4, "full": 3, "coord_norm": 2, "coord_abs": 1}   # a above b in every row; the rest at 0
    sign = 1 if favoured == "a" else -1
    names = sorted({"full"} | set(DEMO_ABLATION_DIFF) | {"voxel_masking"})
    records = [{"variant": name, "seed": s, "probe_map": 0.5 + sign * 0.1 * ranks.get(name, 0) + 0.01 * s}
               for name in names + ["random"] for s in range(3)]
    table, summary = ablation_table.ablation_table(records, names, [0, 1, 2])
    paper = [c for c in summary["comparisons"] if "paper" in c]
    assert [c["comparison"] for c in paper] == [row[0] for row in ablation_table.paper_comparisons()]
    verdict = "agrees (interval excludes 0)" if favoured == "a" else "opposite (interval excludes 0)"
    for c in paper:
        assert c["agrees"] == (favoured == "a") and c["interval_excludes_zero"]
        assert next(line for line in table.splitlines() if line.startswith(c["comparison"])).endswith(verdict)


def test_every_data_file_of_the_probe_is_package_data():
    import ast

    setup = ast.parse((REPO / "setup.py").read_text())
    call = next(node for node in ast.walk(setup)
                if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "setup")
    package_data = ast.literal_eval(next(k.value for k in call.keywords if k.arg == "package_data"))
    probe_dir = REPO / "pcdet_bevmae" / "probe"
    data = sorted(p.name for p in probe_dir.iterdir() if p.is_file() and p.suffix not in (".py", ".pyc"))
    assert ablation_table.PAPER_TABLE.parent == probe_dir and ablation_table.PAPER_TABLE.name in data
    assert sorted(package_data["pcdet_bevmae.probe"]) == data


def test_parse_frames():
    assert study.parse_frames("2,4,8") == [2, 4, 8] and study.parse_frames(None) == [None]
    with pytest.raises(Exception):
        study.parse_frames("2,x")
    with pytest.raises(Exception):
        study.parse_frames("0")
    assert np.isnan(sweep_tables.class_map({"ap": {"Cyclist": {"1.0": float("nan"), "2.0": 0.5}}}, "Cyclist"))


def test_parse_encoder_rates():
    from pcdet_bevmae.probe.cli import parse_best_rates, parse_rates

    assert parse_rates(None, 0.002) == [0.0002] and parse_rates("2e-4,6.7e-4,2e-3", 1.0) == [2e-4, 6.7e-4, 2e-3]
    assert parse_best_rates("pretrained=2e-4,random=2e-3") == {"pretrained": 2e-4, "random": 2e-3}
    assert parse_best_rates("pretrained=2e-4,random=2e-3,random_steps=144")["random_steps"] == 144
    for bad in ("x", "0,1e-3", "-1"):
        with pytest.raises(ValueError, match="--encoder_lr"):
            parse_rates(bad, 1.0)
    for bad in ("pretrained=1e-3", "pretrained=1e-3,random=x", "pretrained=1e-3,random=0",
                "pretrained=1e-3,random=1e-3,random_steps=0.5"):
        with pytest.raises(ValueError, match="--best_encoder_lr"):
            parse_best_rates(bad)


def test_the_grid_runs_every_init_at_every_rate_and_a_test_run_the_chosen_ones(tiny_scenes, tmp_path, monkeypatch,
                                                                               one_thread):  # noqa: F811
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
    from pcdet_bevmae.probe import cli

    setup = _setup(tiny_scenes)
    ckpt = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(finetune.build_probe_model(setup.cfg, setup.setups[2].train.dataset,
                                                                 seed=5)), ckpt)
    seen = []
    real = study.finetune_once

    def spy(modules, *args, **kw):
        seen.append((args[7].encoder_lr, args[7].steps))            # opts, as the optimizer gets them
        return real(modules, *args, **kw)
    monkeypatch.setattr(study, "finetune_once", spy)
    common = ["--cfg_file", DEMO_CFG, "--data", str(tiny_scenes), "--finetune", "--seeds", "1", "--steps", "1",
              "--batch_size", "2", "--hidden", "8", "--train_frames", "1", "--compare", str(ckpt)]
    tail = ["--set", "DATA_CONFIG.POINT_CLOUD_RANGE", str(PROBE_RANGE)]
    payload = cli.main(common + ["--encoder_lr", "1e-4,1e-3"] + tail)
    assert sorted((r["init"], r["encoder_lr"]) for r in payload["runs"]) == [
        ("pretrained", 1e-4), ("pretrained", 1e-3), ("random", 1e-4), ("random", 1e-3)]
    assert sorted(seen) == [(1e-4, 1), (1e-4, 1), (1e-3, 1), (1e-3, 1)]
    seen.clear()
    payload = cli.main(common + ["--best_encoder_lr", "pretrained=1e-4,random=1e-3,random_steps=2"] + tail)
    assert sorted((r["init"], r["encoder_lr"], r["steps"]) for r in payload["runs"]) == [
        ("pretrained", 1e-4, 1), ("random", 1e-4, 1), ("random", 1e-3, 2)]
    assert sorted(seen) == [(1e-4, 1), (1e-4, 1), (1e-3, 2)]
    assert payload["summary"]["box_map"]["each at its best"][0]["steps"] == [1, 2]
    assert set(payload["summary"]["box_map"]) == {"same rate", "each at its best"}
    assert len(payload["provenance"]["ckpt_sha256"]) == 64


def test_scoring_mid_run_leaves_the_run_as_it_was(tiny_scenes, one_thread):  # noqa: F811
    """--eval_every scores the held-out frames during training: the losses, the final weights and score are those
    of the same run without it, and the curve ends at the final score."""
    setup = _setup(tiny_scenes)
    inner = setup.setups[2]
    results, weights = [], []
    for every in (0, 1):
        modules = finetune.build_trainable_encoder(setup.cfg, inner.train.dataset, seed=0)
        results.append(finetune.finetune_once(modules, setup.train_samples[2], inner.train_targets,
                                              setup.val_samples, inner.val_truths, inner.grid, inner.class_names,
                                              0, _ft_opts(steps=3, eval_every=every)))
        weights.append(torch.nn.ModuleList(modules).state_dict())
    plain, scored = results
    assert plain["losses"] == scored["losses"]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert [c["step"] for c in scored["curve"]] == [1, 2, 3] and [c["step"] for c in plain["curve"]] == [3]
    assert scored["curve"][-1]["box_map"] == plain["box_map"] == scored["box_map"]
    assert scored["probe_map"] == plain["probe_map"]
