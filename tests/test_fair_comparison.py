"""tools/scripts/fair_comparison.sh end to end on tiny scenes: the validation grid chooses per init, random init's
longer schedule is decided on validation, and the test runs are the chosen arms, joined by one report."""
import json
import os
import subprocess
import sys

from conftest import REPO
from test_probe import PROBE_RANGE, _demo_cfg, tiny_scenes  # noqa: F401


def test_the_script_chooses_on_validation_and_scores_the_chosen_arms(tiny_scenes, tmp_path):  # noqa: F811
    from pcdet_bevmae.engine.checkpoint import checkpoint_state, save_checkpoint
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
    out = tmp_path / "out"
    proc = subprocess.run(["bash", str(REPO / "tools/scripts/fair_comparison.sh"), str(out)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=900)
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
