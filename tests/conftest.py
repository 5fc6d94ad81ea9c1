"""Shared fixtures: the shipped Waymo config shrunk to a tiny range, and a DataProcessor runner.

With $OPENPCDET_SRC set (`make test-openpcdet`), OpenPCDet is made importable first, before `pcdet_bevmae` is
imported and registers into it: see openpcdet_site/openpcdet_env.py.
"""
import copy
import logging
import os
import signal
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from easydict import EasyDict

sys.path.insert(0, str(Path(__file__).resolve().parent / "openpcdet_site"))
import openpcdet_env  # noqa: E402

OPENPCDET_ORIGIN = None
if os.environ.get(openpcdet_env.ENV_SRC):
    OPENPCDET_ORIGIN = openpcdet_env.activate(os.environ[openpcdet_env.ENV_SRC])
    openpcdet_env.export_to_subprocesses(os.environ[openpcdet_env.ENV_SRC])
    openpcdet_env.cuda_calls_fall_back_to_cpu()

from pcdet_bevmae.config import cfg_from_yaml_file  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# 64 x 64 x 40 fine voxels of 0.1 x 0.1 x 0.15 m -> 8 x 8 BEV cells of 0.8 m; sparse shape [41, 64, 64].
TINY_RANGE = [0.0, 0.0, -2.0, 6.4, 6.4, 4.0]

_LOADED = {}


class Lines(logging.Handler):
    """Collects the messages a logger emits."""

    def __init__(self):
        super().__init__()
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def logger_with_lines(name):
    """(a fresh INFO logger that only collects, its list of messages)."""
    logger, handler = logging.getLogger(f"tests.{name}"), Lines()
    logger.handlers, logger.propagate = [handler], False
    logger.setLevel(logging.INFO)
    return logger, handler.lines


def shipped_cfg(name="bevmae_pretrain_paper"):
    """A fresh copy of cfgs/waymo/<name>.yaml (loaded once per session); by default the paper's recipe, whose
    target and density term the tests' hand computations follow."""
    if name not in _LOADED:
        _LOADED[name] = cfg_from_yaml_file(REPO / "cfgs" / "waymo" / f"{name}.yaml")
    return copy.deepcopy(_LOADED[name])


def make_tiny_cfg(name="bevmae_pretrain_paper", pcr=TINY_RANGE, ratio=0.7, max_points=5, max_voxels=20000,
                  augment=False, shuffle=False, coord_target="normalized", density_target="occupied_volume"):
    """The shipped config (same structure, same steps) on a tiny range; augmentation and shuffling off unless
    asked for, so point order and positions are predictable."""
    cfg = shipped_cfg(name)
    data = cfg.DATA_CONFIG
    data.POINT_CLOUD_RANGE = list(pcr)
    if not augment:
        data.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    steps["shuffle_points"].SHUFFLE_ENABLED = EasyDict(train=shuffle, test=shuffle)
    vox = steps["transform_points_to_voxels"]
    vox.MAX_POINTS_PER_VOXEL = max_points
    vox.MAX_NUMBER_OF_VOXELS = EasyDict(train=max_voxels, test=max_voxels)
    mask = steps["bev_mae_masking"]
    mask.MASK_RATIO = ratio
    mask.COORD_TARGET = coord_target
    mask.DENSITY_TARGET = density_target
    return cfg


def run_processor(processor, points, key=(0, 0, 0)):
    """One hand-made sample through a DataProcessor, with a fixed per-sample random key."""
    data = {"points": np.ascontiguousarray(points, dtype=np.float32), "use_lead_xyz": True,
            "sample_rng_key": tuple(key)}
    return processor.forward(data)


@pytest.fixture
def tiny_cfg():
    return make_tiny_cfg


@pytest.fixture
def processor_for():
    """processor_for(cfg, training=True) -> DataProcessor built from cfg.DATA_CONFIG."""
    from pcdet_bevmae.processor import DataProcessor

    def build(cfg, training=True):
        data = cfg.DATA_CONFIG
        num_features = len(data.POINT_FEATURE_ENCODING.used_feature_list)
        return DataProcessor(data.DATA_PROCESSOR, point_cloud_range=data.POINT_CLOUD_RANGE, training=training,
                             num_point_features=num_features)
    return build


@pytest.fixture
def process():
    return run_processor


@pytest.fixture
def free_port():
    """A TCP port of this machine that nothing listens on, for a torch.distributed rendezvous."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def one_thread():
    """Run torch single-threaded: on a 2-core machine shared with other work, OpenMP's spinning threads make
    small sparse-conv steps up to 10x slower and the timing erratic."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class DetectorDataset:
    """The attributes a detector (Detector3DTemplate / BEVMAE) reads from its dataset, from a config alone."""

    def __init__(self, cfg):
        from types import SimpleNamespace

        from pcdet_bevmae.geometry import grid_of

        data = cfg.DATA_CONFIG
        self.class_names = list(cfg.CLASS_NAMES)
        self.dataset_cfg = data
        self.point_cloud_range, self.voxel_size, self.grid_size = grid_of(data)
        self.point_feature_encoder = SimpleNamespace(
            num_point_features=len(data.POINT_FEATURE_ENCODING.used_feature_list))
        self.depth_downsample_factor = None
        self.training = False


# ------------------------------------------------------------------------------------------ the OpenPCDet step


@pytest.fixture(autouse=True)
def _openpcdet_global_cfg():
    """OpenPCDet's scripts merge every config they read into its one global `pcdet.config.cfg`: each test
    starts from the cfg the one before it found."""
    if OPENPCDET_ORIGIN is None:
        yield
        return
    import pcdet.config

    saved = copy.deepcopy(dict(pcdet.config.cfg))
    yield
    pcdet.config.cfg.clear()
    pcdet.config.cfg.update(saved)


@pytest.fixture(scope="session", autouse=True)
def no_process_outlives_the_session(tmp_path_factory):
    """Kills what a test left running in its tmp folder and warns with the command line, which names the test."""
    yield
    from processes import leftovers

    for pid, line in leftovers(str(tmp_path_factory.getbasetemp())):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            continue
        warnings.warn(f"a test left process {pid} running, killed: {line[:400]}")


def pytest_report_header(config):
    if OPENPCDET_ORIGIN is not None:
        return f"OpenPCDet: {OPENPCDET_ORIGIN}"
    return None


def pytest_sessionfinish(session, exitstatus):
    """In the OpenPCDet step a skipped test is a failure: these tests exist to run there."""
    if OPENPCDET_ORIGIN is None:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if skipped:
        for report in skipped:
            reporter.write_line(f"SKIPPED in the OpenPCDet step (counts as a failure): {report.nodeid} "
                                f"{report.longrepr[-1] if isinstance(report.longrepr, tuple) else ''}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
