"""Shared fixtures: the shipped Waymo config shrunk to a tiny range, and a DataProcessor runner.

With $OPENPCDET_SRC set (`make test-openpcdet`), OpenPCDet is made importable first, before `pcdet_bevmae` is
imported and registers into it: see openpcdet_site/openpcdet_env.py.
"""
import copy
import io
import logging
import os
import runpy
import shutil
import signal
import sys
import warnings
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass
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


def decoded_map(blocks, bev):
    """The decoder's block on the whole [B, C, H, W] map. The window transformer decodes every window
    (`partition`, `forward_windows`); its windows are put back in place and the padding is cropped."""
    if not hasattr(blocks, "forward_windows"):
        return blocks(bev)
    b, c, h, w = bev.shape
    ws = blocks.window_size
    rows, cols = -(-h // ws), -(-w // ws)
    tokens, valid = blocks.partition(bev)
    windows = blocks.forward_windows(tokens, valid.repeat(b, 1)).view(b, rows, cols, ws, ws, c)
    return windows.permute(0, 5, 1, 3, 2, 4).reshape(b, c, rows * ws, cols * ws)[:, :, :h, :w]


# ------------------------------------------------------------------------------ command lines in this process

@dataclass
class Finished:
    """How a command line run in this process ended, as subprocess.run would report it."""
    returncode: int
    stdout: str
    stderr: str

    @property
    def output(self):
        return self.stdout + self.stderr


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1, signal.SIGUSR2, signal.SIGHUP)


def run_in_process(call):
    """`call()` with stdout and stderr captured, ended as the interpreter ends a process: SystemExit(None) is
    exit code 0, a message is printed to stderr with code 1. The package's logger and the signal handlers that
    the command changes are put back."""
    logger = logging.getLogger("pcdet_bevmae")
    saved_logger = (list(logger.handlers), logger.level, logger.propagate)
    saved_signals = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    out, err = io.StringIO(), io.StringIO()
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                call()
                code = 0
            except SystemExit as stop:
                code = stop.code
                if code is None:
                    code = 0
                elif not isinstance(code, int):
                    print(code, file=sys.stderr)
                    code = 1
    finally:
        for handler in logger.handlers:
            if handler not in saved_logger[0]:
                handler.close()
        logger.handlers, logger.level, logger.propagate = saved_logger
        for signum, handler in saved_signals.items():
            signal.signal(signum, handler)
    return Finished(code, out.getvalue(), err.getvalue())


def run_python(path, argv, cwd=None):
    """`python path *argv` (or, with a dotted `path`, `python -m path *argv`) in this process, from `cwd`."""
    saved_argv, saved_path, saved_cwd = list(sys.argv), list(sys.path), os.getcwd()

    def call():
        if cwd is not None:
            os.chdir(cwd)
        sys.argv = [str(path), *map(str, argv)]
        if str(path).endswith(".py"):
            runpy.run_path(str(path), run_name="__main__")
        else:
            runpy.run_module(str(path), run_name="__main__", alter_sys=True)
    try:
        return run_in_process(call)
    finally:
        sys.argv, sys.path[:] = saved_argv, saved_path
        os.chdir(saved_cwd)


def train_in_process(argv, cwd=None):
    """`python tools/train.py *argv` in this process (one rank)."""
    return run_python(REPO / "tools" / "train.py", argv, cwd=cwd)


# ------------------------------------------------------------------------------ generated data, one per session
# Read-only: a test that changes files copies the folder first (`copy_of`).

@pytest.fixture(scope="session")
def waymo_root(tmp_path_factory):
    """Processed Waymo (OpenPCDet's layout): 2 sequences of 4 demo frames, no annotations."""
    from pcdet_bevmae.demo import write_waymo_processed

    root = tmp_path_factory.mktemp("waymo")
    write_waymo_processed(root, num_sequences=2, frames_per_sequence=4, seed=3, with_annos=False,
                          num_beams=16, azimuth_steps=512, progress=False)
    return root


@pytest.fixture(scope="session")
def demo_scans(tmp_path_factory):
    """demo_scans(num_frames, num_beams=16, azimuth_steps=512) -> a folder of that many demo .bin scans (seed 5)."""
    from pcdet_bevmae.demo import write_folder

    folders = {}

    def folder(num_frames, num_beams=16, azimuth_steps=512):
        key = (num_frames, num_beams, azimuth_steps)
        if key not in folders:
            folders[key] = tmp_path_factory.mktemp("scans_{}_{}x{}".format(*key))
            write_folder(folders[key], num_frames=num_frames, seed=5, fmt="bin", num_beams=num_beams,
                         azimuth_steps=azimuth_steps, progress=False)
        return folders[key]
    return folder


def copy_of(folder, where):
    """A copy of `folder` at `where`, for a test that changes its files."""
    return Path(shutil.copytree(folder, where))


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
