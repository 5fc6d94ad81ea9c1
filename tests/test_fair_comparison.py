"""tools/scripts/fair_comparison.sh end to end on tiny scenes: the validation grid chooses per init, random init's
longer schedule is decided on validation, and the test runs are the chosen arms, joined by one report."""
import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import REPO
from test_probe import PROBE_RANGE, _demo_cfg, tiny_scenes  # noqa: F401


# The eighth round's mode: no longer schedule, a score curve.
OWN_RATES = {"LONGER": "0", "STEPS": "2", "EVAL_EVERY": "1"}


def _run_script(tiny_scenes, tmp_path, **settings):  # noqa: F811
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
    from pcdet_bevmae.probe.features import open_frames, probe_data_config
    from pcdet_bevmae.probe.run import build_probe_model

    cfg = _demo_cfg(tiny_scenes)
    frames, _ = open_frames(probe_data_config(cfg.DATA_CONFIG))
    ckpt = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(build_probe_model(cfg, frames.dataset, seed=1)), ckpt)
    env = dict(os.environ, PYTHON=sys.executable, OMP_NUM_THREADS="1", CFG=str(REPO / "cfgs/demo/bevmae_demo.yaml"),
               CKPT=str(ckpt), LABELLED=str(tiny_scenes), VALIDATION=str(tiny_scenes), TEST=str(tiny_scenes),
               STEPS="1", GRID="1e-4,1e-3", VAL_POINTS="1", VAL_SEEDS="1", TEST_POINTS="1", TEST_SEEDS="2",
               EXTRA="--hidden 8 --set DATA_CONFIG.POINT_CLOUD_RANGE [" + ",".join(map(str, PROBE_RANGE)) + "]")
    env.update(settings)
    out = tmp_path / "out"
    proc = subprocess.run(["bash", str(REPO / "tools/scripts/fair_comparison.sh"), str(out)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=900)
    return proc, out


def _rates(out, name):
    return [(r["init"], r["encoder_lr"], r["seed"]) for r in json.loads((out / f"{name}.json").read_text())["runs"]]


def test_the_script_chooses_on_validation_and_scores_the_chosen_arms(tiny_scenes, tmp_path):  # noqa: F811
    proc, out = _run_script(tiny_scenes, tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    grid = json.loads((out / "val_random.json").read_text())["runs"]
    assert sorted(r["encoder_lr"] for r in grid) == [1e-4, 1e-3] and {r["steps"] for r in grid} == {1}
    assert {r["steps"] for r in json.loads((out / "val_random_long.json").read_text())["runs"]} == {2}
    choice = (out / "choice.txt").read_text()
    assert "pretrained=" in choice and "random=" in choice
    test_runs = [r for name in ("test_pretrained_s0", "test_pretrained_s1", "test_random_s0", "test_random_s1")
                 for r in json.loads((out / f"{name}.json").read_text())["runs"]]
    assert sorted({r["seed"] for r in test_runs}) == [0, 1]
    assert len([r for r in test_runs if r["init"] == "pretrained"]) == 2
    assert len([r for r in test_runs if r["init"] == "random"]) in (2, 4)   # one arm when the choices coincide
    report = (out / "test_report.txt").read_text()
    assert "[same rate] box_map" in report and "chosen" not in report


@pytest.fixture(scope="module")
def own_rates_run(tiny_scenes, tmp_path_factory):  # noqa: F811
    return _run_script(tiny_scenes, tmp_path_factory.mktemp("own_rates"), **OWN_RATES)


def test_without_the_longer_schedule_each_init_runs_at_its_own_rate_only(own_rates_run):
    proc, out = own_rates_run
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert not (out / "val_random_long.json").exists()
    val = json.loads((out / "val_random.json").read_text())["runs"]
    assert {c["step"] for r in val for c in r["score_curve"]} == {1, 2}
    choice = dict(item.split("=") for item in (out / "val_report.txt").read_text().split(
        "--best_encoder_lr ")[1].split()[0].split(","))
    for s in (0, 1):
        assert _rates(out, f"test_pretrained_s{s}") == [("pretrained", float(choice["pretrained"]), s)]
        assert _rates(out, f"test_random_s{s}") == [("random", float(choice["random"]), s)]
    if choice["pretrained"] == choice["random"]:
        assert not (out / "test_random_same_s0.json").exists()
    else:
        assert _rates(out, "test_random_same_s1") == [("random", float(choice["pretrained"]), 1)]
        assert "box_map" in (out / "test_same_rate_report.txt").read_text()
    assert "box_map" in (out / "test_report.txt").read_text()


def test_an_init_below_the_floor_stops_the_script_before_any_test_frame(own_rates_run, tiny_scenes,  # noqa: F811
                                                                         tmp_path):
    """On the validation files of the run above, which the script keeps and does not run again."""
    (tmp_path / "out").mkdir()
    for name in ("val_pretrained.json", "val_random.json"):
        shutil.copy(own_rates_run[1] / name, tmp_path / "out" / name)
    proc, out = _run_script(tiny_scenes, tmp_path, MIN_BOX_MAP="1.5", **OWN_RATES)
    assert proc.returncode == 3, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert not list(out.glob("val_*.log"))
    assert "no test runs" in (out / "val_gate.txt").read_text()
    assert not list(out.glob("test_*"))


def test_rates_given_before_replace_the_grid(tiny_scenes, tmp_path):  # noqa: F811
    proc, out = _run_script(tiny_scenes, tmp_path, LONGER="0", RATES="pretrained=0.001,random=0.0001", TEST_SEEDS="1")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert _rates(out, "val_pretrained") == [("pretrained", 0.001, 0)]
    assert _rates(out, "val_random") == [("random", 0.0001, 0)]
    assert _rates(out, "test_pretrained_s0") == [("pretrained", 0.001, 0)]
    assert _rates(out, "test_random_s0") == [("random", 0.0001, 0)]
    assert _rates(out, "test_random_same_s0") == [("random", 0.001, 0)]
