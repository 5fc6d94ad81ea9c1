"""The event-file reader against files tensorboardX writes, and the window means by hand."""
from pathlib import Path

import numpy as np
import pytest
from tensorboardX import SummaryWriter

from conftest import run_python
from pcdet_bevmae.viz.loss_curve import EventFileError, read_scalars, window_means

REPO = Path(__file__).resolve().parents[1]


def write_run(path, values, tag="train/loss"):
    writer = SummaryWriter(log_dir=str(path))
    for step, value in enumerate(values, start=1):
        writer.add_scalar(tag, value, step)
        writer.add_scalar("meta_data/learning_rate", 1e-3 * step, step)
    writer.close()


def test_scalars_come_back_as_written(tmp_path):
    values = [2.5, 1.25, 0.75, 0.5, 0.375, 0.25]
    write_run(tmp_path / "tb", values)
    steps, got = read_scalars(tmp_path, "train/loss")
    assert steps.tolist() == [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(got, values, rtol=1e-7)        # float32 round trip of exact binary fractions
    _, lr = read_scalars(tmp_path, "meta_data/learning_rate")
    np.testing.assert_allclose(lr, 1e-3 * np.arange(1, 7), rtol=1e-6)


def test_a_resumed_run_keeps_the_last_value_of_a_step(tmp_path):
    write_run(tmp_path / "a", [4.0, 3.0, 2.0])
    write_run(tmp_path / "b", [9.0, 8.0])                     # a later file rewrites steps 1 and 2
    steps, got = read_scalars(tmp_path, "train/loss")
    assert steps.tolist() == [1, 2, 3]
    assert got.tolist() == [9.0, 8.0, 2.0]                    # files in path order: b/ after a/


def test_window_means_by_hand():
    steps = np.arange(1, 11)
    values = np.arange(10, dtype=np.float64)
    assert window_means(steps, values, 5) == [(1, 2, 0.5), (3, 4, 2.5), (5, 6, 4.5), (7, 8, 6.5), (9, 10, 8.5)]


def test_no_event_file_and_a_corrupt_one_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no TensorBoard event files"):
        read_scalars(tmp_path, "train/loss")
    bad = tmp_path / "events.out.tfevents.1.x"
    bad.write_bytes(b"\x01" * 40)
    with pytest.raises(EventFileError, match="events.out.tfevents.1.x"):
        read_scalars(tmp_path, "train/loss")


def test_the_tool_prints_the_windows(tmp_path):
    write_run(tmp_path / "run" / "tensorboard", [float(v) for v in range(20, 0, -1)])
    proc = run_python(REPO / "tools" / "loss_curve.py", [tmp_path / "run", "--windows", "4"])
    assert proc.returncode == 0, proc.stderr
    assert "1-5: 18.0000" in proc.stdout and "16-20: 3.0000" in proc.stdout
    assert "last window / the one before: 0.375" in proc.stdout   # 3 / 8


def test_the_tool_reads_the_fine_tuning_loss_of_a_probe_json(tmp_path):
    path = tmp_path / "sweep.json"
    path.write_text('{"runs": [{"init": "random", "train_frames": 8, "seed": 3, "loss_curve": [4, 3, 2, 1]}]}')
    proc = run_python(REPO / "tools" / "loss_curve.py", [path, "--windows", "2"])
    assert proc.returncode == 0, proc.stderr
    assert "random frames 8 seed 3: 4 iterations" in proc.stdout and "1-2: 3.5000  3-4: 1.5000" in proc.stdout
