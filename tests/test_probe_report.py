"""`tools/probe.py --report`: runs split over processes give the table of one run over the union of seeds."""
import json

import numpy as np
import pytest

from pcdet_bevmae.probe.cli import main
from pcdet_bevmae.probe.errors import ProbeError
from pcdet_bevmae.probe.report import report_runs

CLASSES = ("Vehicle", "Pedestrian")


def record(init, seed, value, point=8):
    ap = {name: {"1.0": value, "2.0": value} for name in CLASSES}
    return {"init": init, "train_frames": point, "seed": seed, "probe_map": value, "ap": ap,
            "mean": {"1.0": value, "2.0": value}, "point": point}


def sweep_file(path, seeds, pre, rnd, steps=24, point=8):
    runs = [r for s, a, b in zip(seeds, pre, rnd)
            for r in (record("pretrained", s, a, point), record("random", s, b, point))]
    payload = {"kind": "finetune_sweep", "ckpt": "x.pth", "seeds": seeds, "held_out_frames": ["f0", "f1"],
               "args": {"steps": steps}, "summary": [], "runs": runs, "seconds": 1.0}
    path.write_text(json.dumps(payload))
    return path


def test_two_halves_make_the_table_of_the_whole(tmp_path, capsys):
    a = sweep_file(tmp_path / "a.json", [0, 1, 2], [0.5, 0.6, 0.7], [0.4, 0.45, 0.5])
    b = sweep_file(tmp_path / "b.json", [3, 4], [0.55, 0.65], [0.5, 0.5])
    table, merged = report_runs([a, b], tmp_path / "all.json")
    diff = np.array([0.1, 0.15, 0.2, 0.05, 0.15])
    half = 2.7764 * diff.std(ddof=1) / np.sqrt(5)                 # t_{0.975, 4}
    (row,) = merged["summary"]["probe_map"]["paired"]
    np.testing.assert_allclose(row["difference"], [diff.mean(), diff.std(ddof=1), diff.mean() - half,
                                                   diff.mean() + half], rtol=1e-9)
    assert row["wins"] == 5 and merged["seeds"] == [0, 1, 2, 3, 4] and len(merged["runs"]) == 10
    assert f"{diff.mean():+.3f} [{diff.mean() - half:+.3f}, {diff.mean() + half:+.3f}]" in table
    assert json.loads((tmp_path / "all.json").read_text())["summary"] == merged["summary"]
    main(["--report", str(a), str(b)])
    assert f"{diff.mean():+.3f}" in capsys.readouterr().out


def test_a_point_run_later_with_fewer_seeds_has_its_own_interval(tmp_path):
    full = sweep_file(tmp_path / "a.json", [0, 1, 2, 3], [0.5, 0.6, 0.7, 0.6], [0.4, 0.45, 0.5, 0.5])
    later = sweep_file(tmp_path / "b.json", [0, 1], [0.3, 0.5], [0.4, 0.4], point=16)
    table, merged = report_runs([full, later])
    eight, sixteen = merged["summary"]["probe_map"]["paired"]
    assert eight["seeds"] == [0, 1, 2, 3] and eight["wins"] == 4
    diff = np.array([-0.1, 0.1])
    half = 12.7062 * diff.std(ddof=1) / np.sqrt(2)                # t_{0.975, 1}
    assert sixteen["seeds"] == [0, 1] and sixteen["wins"] == 1
    np.testing.assert_allclose(sixteen["difference"], [0.0, diff.std(ddof=1), -half, half], atol=1e-12)
    assert " 1/2 " in table and " 4/4 " in table
    lone = sweep_file(tmp_path / "c.json", [5], [0.5], [0.4], point=32)
    payload = json.loads(lone.read_text())
    payload["runs"] = payload["runs"][:1]                          # the pre-trained run alone
    lone.write_text(json.dumps(payload))
    with pytest.raises(ProbeError, match="32 labelled frames: pre-trained runs at seeds \\[5\\], random init at \\[\\]"):
        report_runs([full, lone])


def test_files_of_other_protocols_are_refused(tmp_path):
    a = sweep_file(tmp_path / "a.json", [0], [0.5], [0.4], steps=24)
    b = sweep_file(tmp_path / "b.json", [1], [0.5], [0.4], steps=240)
    with pytest.raises(ProbeError, match="--steps"):
        report_runs([a, b])
    drawn = sweep_file(tmp_path / "c.json", [1], [0.5], [0.4], steps=24)
    payload = json.loads(drawn.read_text())
    payload["args"]["draw_frames"] = True                          # frames drawn per seed: another protocol
    drawn.write_text(json.dumps(payload))
    with pytest.raises(ProbeError, match="--draw_frames"):
        report_runs([a, drawn])


def ablation_file(path, seeds, values):
    """values: {variant: [probe_map per seed]}, random included."""
    runs = [dict(record("random" if name == "random" else "pretrained", s, v), variant=name)
            for name, per_seed in values.items() for s, v in zip(seeds, per_seed)]
    variants = [[name, f"{name}.yaml", f"{name}.pth"] for name in values if name != "random"]
    payload = {"kind": "finetune_ablations", "variants": variants, "seeds": seeds, "held_out_frames": ["f0"],
               "args": {"steps": 24}, "summary": {}, "runs": runs, "seconds": 1.0}
    path.write_text(json.dumps(payload))
    return path


def test_variants_run_later_join_the_table_and_random_init_counts_once(tmp_path):
    first = ablation_file(tmp_path / "a.json", [0, 1, 2], {"a": [0.5, 0.6, 0.7], "random": [0.4, 0.4, 0.5]})
    later = ablation_file(tmp_path / "b.json", [0, 1, 2], {"b": [0.45, 0.5, 0.5], "random": [0.4, 0.4, 0.5]})
    table, merged = report_runs([first, later])
    assert len(merged["runs"]) == 9
    b_minus_a = np.array([-0.05, -0.1, -0.2])
    half = 4.3027 * b_minus_a.std(ddof=1) / np.sqrt(3)             # t_{0.975, 2}
    (row,) = [c for c in merged["summary"]["comparisons"] if c["comparison"] == "b - a"]
    np.testing.assert_allclose(row["here"], [b_minus_a.mean(), b_minus_a.std(ddof=1), b_minus_a.mean() - half,
                                             b_minus_a.mean() + half], rtol=1e-9)
    np.testing.assert_allclose(merged["summary"]["variants"]["b"]["minus_random"][0], 0.05, rtol=1e-9)


def test_a_run_that_scored_otherwise_in_another_file_is_refused(tmp_path):
    first = ablation_file(tmp_path / "a.json", [0], {"a": [0.5], "random": [0.4]})
    later = ablation_file(tmp_path / "b.json", [0], {"b": [0.45], "random": [0.41]})
    with pytest.raises(ProbeError, match="random"):
        report_runs([first, later])
    short = ablation_file(tmp_path / "c.json", [1], {"b": [0.45], "random": [0.4]})
    with pytest.raises(ProbeError, match="every seed"):
        report_runs([first, short])
    without_random = ablation_file(tmp_path / "d.json", [1], {"a": [0.55]})
    with pytest.raises(ProbeError, match="every seed"):  # random init has no run at seed 1
        report_runs([first, without_random])


# ----------------------------------------------------------------------------- the encoder-lr grid, provenance

def grid_file(path, arms, seeds=(0, 1, 2), best=None, provenance=None):
    """arms: {(init, encoder lr): [box_map per seed]} at 2 labelled frames."""
    runs = []
    for (init, rate), values in arms.items():
        for s, v in zip(seeds, values):
            r = dict(record(init, s, 0.5, point=2), encoder_lr=rate, box_map=v,
                     box_ap={name: v for name in CLASSES}, box_iou={name: 0.5 for name in CLASSES})
            runs.append(r)
    payload = {"kind": "finetune_sweep", "ckpt": "x.pth", "seeds": list(seeds), "held_out_frames": ["f0", "f1"],
               "args": {"steps": 24, "best_encoder_lr": best}, "summary": {}, "runs": runs, "seconds": 1.0,
               "provenance": provenance or {"ckpt_sha256": "aa", "held_out_data": "/d/val",
                                            "held_out_frames_digest": "h1", "labelled_data": "/d/lab"}}
    path.write_text(json.dumps(payload))
    return path


VALIDATION = {("pretrained", 1e-4): [0.5, 0.6, 0.7], ("pretrained", 1e-3): [0.4, 0.5, 0.5],
              ("random", 1e-4): [0.3, 0.3, 0.4], ("random", 1e-3): [0.45, 0.5, 0.5]}


def test_validation_grid_chooses_per_init_and_pairs_same_rate_and_each_at_its_best(tmp_path):
    # Means: pre-trained 0.600 at 1e-4, 0.467 at 1e-3 -> 1e-4; random 0.333 at 1e-4, 0.483 at 1e-3 -> 1e-3.
    table, merged = report_runs([grid_file(tmp_path / "v.json", VALIDATION)])
    assert "--best_encoder_lr pretrained=0.0001,random=0.001" in table
    (same,) = merged["summary"]["box_map"]["same rate"]            # both at 1e-4: 0.2, 0.3, 0.3
    (best,) = merged["summary"]["box_map"]["each at its best"]     # 1e-4 against 1e-3: 0.05, 0.1, 0.2
    for row, diff in ((same, np.array([0.2, 0.3, 0.3])), (best, np.array([0.05, 0.1, 0.2]))):
        half = 4.3027 * diff.std(ddof=1) / np.sqrt(3)
        np.testing.assert_allclose(row["difference"], [diff.mean(), diff.std(ddof=1), diff.mean() - half,
                                                       diff.mean() + half], rtol=1e-9)
    assert same["encoder_lr"] == [1e-4, 1e-4] and best["encoder_lr"] == [1e-4, 1e-3]


def test_a_test_run_pairs_at_the_rates_the_validation_chose(tmp_path):
    best = {"pretrained": 1e-4, "random": 1e-3}
    arms = {("pretrained", 1e-4): [0.5, 0.5, 0.6], ("random", 1e-4): [0.4, 0.4, 0.4],
            ("random", 1e-3): [0.6, 0.6, 0.6]}                     # here random init is better at its rate
    table, merged = report_runs([grid_file(tmp_path / "t.json", arms, best=best)])
    assert "--best_encoder_lr" not in table                         # nothing is chosen on test frames
    np.testing.assert_allclose(merged["summary"]["box_map"]["same rate"][0]["difference"][0], 0.4 / 3, rtol=1e-9)
    np.testing.assert_allclose(merged["summary"]["box_map"]["each at its best"][0]["difference"][0], -0.2 / 3,
                               rtol=1e-9)
    other = grid_file(tmp_path / "o.json", arms, seeds=(3, 4, 5), best={"pretrained": 1e-4, "random": 1e-4})
    with pytest.raises(ProbeError, match="best_encoder_lr"):
        report_runs([tmp_path / "t.json", other])


@pytest.mark.parametrize("key", ["ckpt_sha256", "held_out_data", "held_out_frames_digest", "labelled_data"])
def test_files_of_another_checkpoint_or_other_data_are_not_joined(tmp_path, key):
    base = {"ckpt_sha256": "aa", "held_out_data": "/d/val", "held_out_frames_digest": "h1", "labelled_data": "/d/lab"}
    a = grid_file(tmp_path / "a.json", VALIDATION, provenance=base)
    b = grid_file(tmp_path / "b.json", VALIDATION, seeds=(3, 4, 5), provenance=dict(base, **{key: "other"}))
    report_runs([a, grid_file(tmp_path / "c.json", VALIDATION, seeds=(3, 4, 5), provenance=base)])
    with pytest.raises(ProbeError, match=key):
        report_runs([a, b])


def test_one_init_alone_prints_its_scores_per_rate_and_pairs_nothing(tmp_path):
    arms = {("random", 1e-3): [0.45, 0.5, 0.5], ("random", 2e-3): [0.3, 0.3, 0.6]}
    table, merged = report_runs([grid_file(tmp_path / "r.json", arms)])
    assert "0.483" in table and "0.400" in table and "chosen" not in table and merged["summary"] == {}


def test_run_files_keep_data_paths_inside_the_checkout_relative(tmp_path):
    from pcdet_bevmae.config import CHECKOUT_ROOT
    from pcdet_bevmae.probe.study import portable_path

    assert portable_path(CHECKOUT_ROOT / "data" / "finetune" / "test5") == "data/finetune/test5"
    assert portable_path(tmp_path / "scenes") == str((tmp_path / "scenes").resolve())
