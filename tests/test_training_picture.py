"""The BEV picture the training loop writes to TensorBoard (OPTIMIZATION.BEV_PICTURE_INTERVAL): at which
iterations, read back from the event file; never on other ranks; and with no effect on what is trained."""
import io
import logging
import random
import struct
import sys

import numpy as np
import pytest
import torch
from easydict import EasyDict
from matplotlib.colors import to_rgb
from matplotlib.image import imread
from tensorboardX import SummaryWriter
from tensorboardX.proto import event_pb2

from conftest import make_tiny_cfg
from pcdet_bevmae.config import ConfigError, cfg_from_list
from pcdet_bevmae.datasets import build_dataloader
from pcdet_bevmae.engine.optimization import build_optimizer, build_scheduler
from pcdet_bevmae.engine.trainer import load_data_to_device, train_model
from pcdet_bevmae.schema import validate_config
from pcdet_bevmae.viz.bev_picture import COLOURS
from pcdet_bevmae.viz.training_picture import TB_TAG, TrainingPicture
from test_models import build_model, random_scans

NUM_SCANS, EPOCHS = 4, 2          # batch 1: 4 iterations per epoch, 8 in all


def read_events(folder):
    """Every Event of the TFRecord files in `folder` (length, its crc, the bytes, their crc)."""
    events = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, pos = path.read_bytes(), 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            events.append(event_pb2.Event.FromString(data[pos + 12:pos + 12 + length]))
            pos += 12 + length + 4
    return events


def image_events(folder):
    return [(ev.step, v.tag, v.image) for ev in read_events(folder) for v in ev.summary.value
            if v.HasField("image")]


class Warnings(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def make_logger(name):
    logger = logging.getLogger(f"test_training_picture.{name}")
    logger.handlers.clear()
    logger.propagate = False
    caught = Warnings()
    logger.addHandler(caught)
    logger.setLevel(logging.INFO)
    return logger, caught


def tiny_run_cfg(scans_dir, interval):
    cfg = make_tiny_cfg(ratio=0.5)
    data = cfg.DATA_CONFIG
    data.DATASET, data.DATA_PATH = "FolderDataset", str(scans_dir)
    data.SAMPLED_INTERVAL.train = 1
    cfg.OPTIMIZATION.BEV_PICTURE_INTERVAL = interval
    return validate_config(cfg)


@pytest.fixture(scope="module")
def scans_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scans")
    for i, scan in enumerate(random_scans(NUM_SCANS, k=12, seed=9, per_cell=30)):
        np.save(folder / f"{i:02d}.npy", scan)
    return folder


def train(tmp, scans_dir, interval, rank=0, picture_cls=TrainingPicture, tb_log=None):
    """A seeded tiny run through train_model; returns its final weights, the picture object and the warnings."""
    cfg = tiny_run_cfg(scans_dir, interval)
    dataset, loader, sampler = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, workers=0,
                                                training=True, seed=1)
    model = build_model(cfg, dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scheduler, warmup = build_scheduler(optimizer, total_iters_each_epoch=len(loader), total_epochs=EPOCHS,
                                        last_epoch=-1, optim_cfg=cfg.OPTIMIZATION)
    logger, caught = make_logger(tmp.name)
    own_log = tb_log is None
    tb_log = SummaryWriter(log_dir=str(tmp / "tb")) if own_log else tb_log
    picture = picture_cls(cfg, cfg.OPTIMIZATION.BEV_PICTURE_INTERVAL, logger)
    train_model(model, optimizer, loader, sampler, scheduler, cfg.OPTIMIZATION, "cpu", 0, EPOCHS, 0, rank, tb_log,
                tmp / "ckpt", logger, show_bar=False, warmup=warmup, picture=picture)
    if own_log:
        tb_log.close()
    return {k: v.clone() for k, v in model.state_dict().items()}, picture, caught.messages, len(loader)


def test_pictures_at_every_interval_and_the_same_weights_as_without(tmp_path, scans_dir, one_thread):
    on, _, warned, iters = train(tmp_path / "on", scans_dir, interval=3)
    assert iters == NUM_SCANS and not warned
    images = image_events(tmp_path / "on" / "tb")
    assert [(step, tag) for step, tag, _ in images] == [(3, TB_TAG), (6, TB_TAG)]   # of 8 iterations
    for _, _, image in images:
        assert (image.width, image.height) == (800, 1120)      # the BEV, the side view below it
        pixels = imread(io.BytesIO(image.encoded_image_string))[..., :3]
        assert pixels.shape == (1120, 800, 3)
        levels = np.round(pixels * 255).astype(int)
        for name in ("masked", "visible", "true_points", "pred_points"):
            rgb = [int(round(255 * v)) for v in to_rgb(COLOURS[name])]
            assert (levels == rgb).all(axis=-1).any(), name

    off, _, _, _ = train(tmp_path / "off", scans_dir, interval=0)
    assert image_events(tmp_path / "off" / "tb") == []
    assert [ev for ev in read_events(tmp_path / "off" / "tb") if ev.summary.value]   # scalars still written
    assert on.keys() == off.keys()
    for key in on:
        assert torch.equal(on[key], off[key]), key
    init = build_model(tiny_run_cfg(scans_dir, 0), _dataset(scans_dir)).state_dict()
    assert not torch.equal(init["vfe.bevmae_token.weight"], on["vfe.bevmae_token.weight"])   # it did train


def _dataset(scans_dir):
    cfg = tiny_run_cfg(scans_dir, 0)
    return build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, workers=0, training=True, seed=1)[0]


class CountingPicture(TrainingPicture):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = 0

    def capture(self, model, iteration):
        self.calls += 1
        return super().capture(model, iteration)

    def write(self, tb_log, iteration):
        self.calls += 1
        return super().write(tb_log, iteration)


class RecordingLog:
    def __init__(self):
        self.images = []

    def add_scalar(self, *args, **kwargs):
        pass

    def add_image(self, *args, **kwargs):
        self.images.append(args)


def test_no_picture_on_other_ranks(tmp_path, scans_dir, one_thread):
    tb_log = RecordingLog()
    _, picture, _, _ = train(tmp_path / "r1", scans_dir, interval=1, rank=1, picture_cls=CountingPicture,
                             tb_log=tb_log)
    assert picture.calls == 0 and tb_log.images == []


def test_without_matplotlib_training_goes_on_with_one_warning(tmp_path, scans_dir, monkeypatch, one_thread):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    weights, picture, warned, _ = train(tmp_path / "nompl", scans_dir, interval=2)
    assert len(warned) == 1 and "matplotlib" in warned[0] and "viz" in warned[0]
    assert image_events(tmp_path / "nompl" / "tb") == []
    assert (tmp_path / "nompl" / "ckpt" / f"checkpoint_epoch_{EPOCHS}.pth").exists()


def test_a_picture_draws_nothing_random_and_leaves_the_model_as_it_was(scans_dir, one_thread):
    cfg = tiny_run_cfg(scans_dir, 1)
    dataset = _dataset(scans_dir)
    from pcdet_bevmae.datasets.dataset import collate_batch

    model = build_model(cfg, dataset).train()
    batch = load_data_to_device(collate_batch([dataset[(0, 0)], dataset[(1, 0)]]), "cpu")
    logger, caught = make_logger("unit")
    picture = TrainingPicture(cfg, 1, logger, inches=3, dpi=40)
    with picture.capture(model, 1):
        ret, _, _ = model(batch)
    ret["loss"].backward()
    assert not model._forward_hooks                        # the hook is gone after the forward
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    state = {k: v.clone() for k, v in model.state_dict().items()}
    rng = (torch.get_rng_state(), np.random.get_state(), random.getstate())
    tb_log = RecordingLog()
    assert picture.write(tb_log, 1) and not caught.messages
    (tag, image, step), = [args[:3] for args in tb_log.images]
    assert tag == TB_TAG and step == 1 and image.shape == (168, 120, 3) and image.dtype == np.uint8
    assert model.training
    assert torch.equal(torch.get_rng_state(), rng[0]) and random.getstate() == rng[2]
    np_state = np.random.get_state()
    assert np_state[0] == rng[1][0] and np.array_equal(np_state[1], rng[1][1]) and np_state[2:] == rng[1][2:]
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in state.items())
    assert all(torch.equal(g, dict(model.named_parameters())[n].grad) for n, g in grads.items())
    assert not picture.write(tb_log, 2)                    # nothing captured: nothing drawn
    with picture.capture(model, 2):                        # interval 1: every iteration is due
        pass
    assert picture.due(2) and not TrainingPicture(cfg, 0, logger).due(2)


def test_the_interval_key_default_set_and_checks():
    cfg = make_tiny_cfg()
    assert "BEV_PICTURE_INTERVAL" not in cfg.OPTIMIZATION
    assert validate_config(cfg).OPTIMIZATION.BEV_PICTURE_INTERVAL == 200
    cfg = make_tiny_cfg()
    cfg_from_list(["OPTIMIZATION.BEV_PICTURE_INTERVAL", "0"], cfg)
    assert validate_config(cfg).OPTIMIZATION.BEV_PICTURE_INTERVAL == 0
    for bad in (-1, 2.5, True, "often"):
        cfg = make_tiny_cfg()
        cfg.OPTIMIZATION = EasyDict(cfg.OPTIMIZATION, BEV_PICTURE_INTERVAL=bad)
        with pytest.raises(ConfigError, match="OPTIMIZATION.BEV_PICTURE_INTERVAL"):
            validate_config(cfg)
    with pytest.raises(ConfigError, match="BEV_PICTURE_INTERVAL"):
        cfg_from_list(["OPTIMIZATION.BEV_PICTURE_INTERVAL", "often"], make_tiny_cfg())
