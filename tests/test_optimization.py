import io
import math

import pytest
import torch
from easydict import EasyDict
from torch import nn

from pcdet_bevmae.engine.optimization import build_optimizer, build_scheduler, current_lr


def onecycle_cfg(**extra):
    cfg = dict(OPTIMIZER="adam_onecycle", LR=3e-4, WEIGHT_DECAY=0.01, MOMENTUM=0.9,
               MOMS=[0.95, 0.85], PCT_START=0.4, DIV_FACTOR=10, GRAD_NORM_CLIP=10)
    cfg.update(extra)
    return EasyDict(cfg)


def small_model():
    nested = nn.Sequential(nn.Conv2d(4, 2, 1), nn.BatchNorm2d(2))
    return nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nested)


def cos_anneal(a, b, f):
    return b + (a - b) / 2 * (math.cos(math.pi * f) + 1)


def test_onecycle_lr_and_betas_at_known_steps():
    model = small_model()
    opt = build_optimizer(model, onecycle_cfg())
    sched, warmup = build_scheduler(opt, 100, 10, -1, onecycle_cfg())  # T = 1000, phase 2 from 400
    assert warmup is None
    # Phase 1: 3e-5 -> 3e-4 over 400 steps; phase 2: 3e-4 -> 3e-9 over 600 steps.
    expected = {
        0: (3e-5, 0.95),
        200: (1.65e-4, 0.90),
        400: (3e-4, 0.85),
        700: (cos_anneal(3e-4, 3e-9, 0.5), 0.90),
        999: (cos_anneal(3e-4, 3e-9, 599 / 600), cos_anneal(0.85, 0.95, 599 / 600)),
        1000: (3e-9, 0.95),
    }
    for step, (lr, beta1) in expected.items():
        sched.step(step, 3)  # the epoch argument is accepted and ignored
        for group in opt.param_groups:
            assert group["lr"] == pytest.approx(lr, rel=1e-9)
            assert group["betas"][0] == pytest.approx(beta1, rel=1e-9)
            assert group["betas"][1] == 0.99
    sched.step(999)
    assert 4e-9 < current_lr(opt) < 6e-9
    assert current_lr(opt) == pytest.approx(3e-9 + 3e-4 / 2 * (math.cos(math.pi * 599 / 600) + 1))


def test_onecycle_betas_from_cfg_and_resume_sets_lr():
    cfg = onecycle_cfg(BETAS=[0.9, 0.999])
    opt = build_optimizer(small_model(), cfg)
    assert opt.param_groups[0]["betas"] == (0.95, 0.999)
    # Resuming after epoch 3 (0-based) starts at iteration 400, the peak.
    build_scheduler(opt, 100, 10, 3, cfg)
    assert current_lr(opt) == pytest.approx(3e-4)
    assert opt.param_groups[1]["betas"] == pytest.approx((0.85, 0.999))


def test_decoupled_weight_decay_one_step_by_hand():
    model = small_model()
    cfg = onecycle_cfg(WEIGHT_DECAY=0.5)
    opt = build_optimizer(model, cfg)
    sched, _ = build_scheduler(opt, 100, 10, -1, cfg)
    sched.step(0)
    lr, wd, (b1, b2), eps = 3e-5, 0.5, opt.param_groups[0]["betas"], 1e-8

    lin_w, bn_w = model[0].weight, model[1].weight
    with torch.no_grad():
        bn_w.fill_(2.0)
    before_lin, before_bn = lin_w.detach().clone(), bn_w.detach().clone()
    grad = torch.linspace(-3.0, 2.0, lin_w.numel()).reshape(lin_w.shape)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    lin_w.grad = grad.clone()
    opt.step()

    # Adam's first step, bias-corrected, computed from its definition.
    m_hat = ((1 - b1) * grad) / (1 - b1)
    v_hat = ((1 - b2) * grad * grad) / (1 - b2)
    expected_lin = before_lin * (1 - lr * wd) - lr * m_hat / (v_hat.sqrt() + eps)
    torch.testing.assert_close(lin_w.detach(), expected_lin, rtol=0, atol=1e-7)
    # Zero gradient: only the decoupled decay moves it (an L2 term would add a full-size Adam step).
    torch.testing.assert_close(bn_w.detach(), before_bn * (1 - lr * wd), rtol=0, atol=1e-9)


def test_two_param_groups_bn_second():
    model = small_model()
    opt = build_optimizer(model, onecycle_cfg())
    assert len(opt.param_groups) == 2
    ids = [{id(p) for p in g["params"]} for g in opt.param_groups]
    bn_modules = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    bn = {id(p) for m in bn_modules for p in m.parameters()}
    assert ids[1] == bn and len(bn) == 4
    assert ids[0] == {id(p) for p in model.parameters()} - bn
    assert all(g["weight_decay"] == 0.01 for g in opt.param_groups)


class Scale(nn.Module):
    def __init__(self):
        super().__init__()
        self.gain = nn.Parameter(torch.ones(3))


class NonLeafOwner(nn.Module):
    def __init__(self, trainable=True):
        super().__init__()
        self.fc = nn.Linear(3, 3)
        self.mask_token = nn.Parameter(torch.zeros(3), requires_grad=trainable)


def test_param_on_non_leaf_module_raises():
    model = nn.Sequential(nn.Linear(3, 3), nn.Sequential(NonLeafOwner()))
    with pytest.raises(ValueError, match=r"'1\.0\.mask_token'.*leaf module"):
        build_optimizer(model, onecycle_cfg())
    # Frozen, it is legitimately left out.
    build_optimizer(nn.Sequential(NonLeafOwner(trainable=False)), onecycle_cfg())


def test_leaf_module_holding_only_a_parameter_is_included():
    model = nn.Sequential(nn.Linear(3, 3), Scale())
    opt = build_optimizer(model, onecycle_cfg())
    assert any(p is model[1].gain for p in opt.param_groups[0]["params"])


def test_unknown_optimizer_and_missing_key_messages():
    with pytest.raises(ValueError) as err:
        build_optimizer(small_model(), onecycle_cfg(OPTIMIZER="adamw_fancy"))
    for part in ("OPTIMIZATION.OPTIMIZER", "'adamw_fancy'", "adam, sgd, adam_onecycle"):
        assert part in str(err.value)
    cfg = onecycle_cfg()
    del cfg["LR"]
    with pytest.raises(ValueError, match=r"OPTIMIZATION\.LR\b"):
        build_optimizer(small_model(), cfg)
    cfg = onecycle_cfg()
    del cfg["PCT_START"]
    opt = build_optimizer(small_model(), cfg)
    with pytest.raises(ValueError, match=r"OPTIMIZATION\.PCT_START"):
        build_scheduler(opt, 10, 2, -1, cfg)


def test_adam_step_decay_and_sgd():
    cfg = EasyDict(OPTIMIZER="adam", LR=0.01, WEIGHT_DECAY=1e-4, DECAY_STEP_LIST=[2, 4],
                   LR_DECAY=0.1, LR_CLIP=5e-4, LR_WARMUP=False)
    model = small_model()
    opt = build_optimizer(model, cfg)
    assert isinstance(opt, torch.optim.Adam) and not isinstance(opt, torch.optim.AdamW)
    assert opt.param_groups[0]["weight_decay"] == 1e-4
    sched, warmup = build_scheduler(opt, 10, 6, -1, cfg)
    assert warmup is None
    for it, lr in [(0, 0.01), (19, 0.01), (20, 1e-3), (39, 1e-3), (40, 5e-4), (59, 5e-4)]:
        sched.step(it)
        assert current_lr(opt) == pytest.approx(lr)
    build_scheduler(opt, 10, 6, 2, cfg)  # resume after epoch 2 -> epoch 3 -> one decay
    assert current_lr(opt) == pytest.approx(1e-3)

    cfg.update(OPTIMIZER="sgd", MOMENTUM=0.8)
    opt = build_optimizer(model, cfg)
    assert isinstance(opt, torch.optim.SGD) and opt.param_groups[0]["momentum"] == 0.8
    sched, _ = build_scheduler(opt, 10, 6, -1, cfg)
    sched.step(25)
    assert current_lr(opt) == pytest.approx(1e-3)


def test_cosine_warmup():
    cfg = EasyDict(OPTIMIZER="adam", LR=0.01, WEIGHT_DECAY=0.0, DECAY_STEP_LIST=[5], LR_DECAY=0.1,
                   LR_CLIP=1e-7, LR_WARMUP=True, WARMUP_EPOCH=1, DIV_FACTOR=10)
    opt = build_optimizer(small_model(), cfg)
    sched, warmup = build_scheduler(opt, 10, 6, -1, cfg)
    assert current_lr(opt) == pytest.approx(1e-3)
    warmup.step(5)
    assert current_lr(opt) == pytest.approx(1e-3 + (0.01 - 1e-3) * (1 - math.cos(math.pi * 0.5)) / 2)
    warmup.step(10)
    assert current_lr(opt) == pytest.approx(0.01)


def test_optimizer_state_dict_is_weights_only_loadable():
    model = small_model()
    opt = build_optimizer(model, onecycle_cfg())
    sched, _ = build_scheduler(opt, 10, 2, -1, onecycle_cfg())
    sched.step(3)
    model.train()
    model[2](model[1](model[0](torch.randn(5, 3)))[..., None, None]).sum().backward()
    opt.step()
    buf = io.BytesIO()
    torch.save(opt.state_dict(), buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    assert loaded["param_groups"][0]["lr"] == current_lr(opt)
    assert type(loaded["param_groups"][0]["lr"]) is float


class LrLog:
    """Stands in for the TensorBoard writer: keeps the lr the loop logs after each step."""

    def __init__(self):
        self.lr = {}

    def add_scalar(self, tag, value, step):
        if tag == "meta_data/learning_rate":
            self.lr[step - 1] = value     # logged after the step of iteration step - 1


def _warmup_run(ckpt_dir, start_epoch, warmup_epochs, epochs=3):
    """The real loop (train_model) over 4 one-scan batches per epoch of a tiny BEV-MAE, sgd with warm-up."""
    import logging

    from conftest import make_tiny_cfg
    from pcdet_bevmae.datasets import EpochDistributedSampler
    from pcdet_bevmae.datasets.dataset import collate_batch
    from pcdet_bevmae.engine.trainer import train_model
    from test_models import ListDataset, build_model, random_scans

    cfg = make_tiny_cfg()
    cfg.OPTIMIZATION = EasyDict(OPTIMIZER="sgd", LR=0.01, MOMENTUM=0.9, WEIGHT_DECAY=0.0, DECAY_STEP_LIST=[2],
                                LR_DECAY=0.1, LR_CLIP=1e-7, LR_WARMUP=True, WARMUP_EPOCH=warmup_epochs,
                                DIV_FACTOR=10, GRAD_NORM_CLIP=10)
    dataset = ListDataset(cfg, random_scans(4, seed=2))
    sampler = EpochDistributedSampler(dataset, num_replicas=1, rank=0, shuffle=True, seed=0)
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, sampler=sampler, collate_fn=collate_batch)
    model = build_model(cfg, dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scheduler, warmup = build_scheduler(optimizer, len(loader), epochs, start_epoch - 1, cfg.OPTIMIZATION)
    log = LrLog()
    train_model(model, optimizer, loader, sampler, scheduler, cfg.OPTIMIZATION, "cpu", start_epoch, epochs,
                start_epoch * len(loader), 0, log, ckpt_dir, logging.getLogger("test"), ckpt_save_interval=100,
                show_bar=False, warmup=warmup)
    return log.lr


def test_lr_warmup_replaces_the_schedule_in_the_first_epochs(tmp_path, one_thread):
    """OpenPCDet: CosineWarmupLR(T_max = WARMUP_EPOCH * iters, eta_min = LR / DIV_FACTOR) while
    epoch < WARMUP_EPOCH, then LambdaLR's step decay; numbers worked out by hand (4 iterations an epoch)."""
    lr = _warmup_run(tmp_path, start_epoch=0, warmup_epochs=1)
    eta_min = 0.01 / 10
    for it in range(4):
        assert lr[it] == pytest.approx(eta_min + (0.01 - eta_min) * (1 - math.cos(math.pi * it / 4)) / 2)
    assert [round(lr[it], 7) for it in (0, 1, 2, 3)] == [0.001, 0.002318, 0.0055, 0.008682]
    assert all(lr[it] == pytest.approx(0.01) for it in range(4, 8))     # epoch 1: the main schedule
    assert all(lr[it] == pytest.approx(0.001) for it in range(8, 12))   # epoch 2 >= DECAY_STEP_LIST[0]


def test_lr_warmup_continues_after_a_resume_inside_it(tmp_path, one_thread):
    lr = _warmup_run(tmp_path, start_epoch=1, warmup_epochs=2)    # resumed after epoch 0 of 2 warm-up
    assert sorted(lr) == list(range(4, 12))
    assert [round(lr[it], 7) for it in (4, 5, 6, 7)] == [0.0055, 0.0072221, 0.008682, 0.0096575]
    assert all(lr[it] == pytest.approx(0.001) for it in range(8, 12))
