"""`tools/probe.py --report`: one table from the JSON files of fine-tuning runs split over processes (seeds or
points) or run later (variants), as if they were one run. JSON and numpy only: a report starts without torch."""
import argparse
import json
from pathlib import Path

from .ablation_table import ablation_table
from .errors import ProbeError
from .sweep_tables import sweep_report

# Provenance entries that every joined file must share (files written before they existed have none).
SHARED_PROVENANCE = ("ckpt_sha256", "held_out_data", "held_out_frames_digest", "labelled_data")


def _unique_runs(records):
    """Runs in order, one per (variant or init, point, seed): a run present in two files (e.g. random init, which
    every ablation file reruns) is kept once, and must have scored the same in both."""
    kept = {}
    for r in records:
        key = (r.get("variant", r.get("init")), r.get("point"), r["seed"], r.get("encoder_lr"))
        if key in kept and kept[key]["probe_map"] != r["probe_map"]:
            raise ProbeError(f"--report: run {key} scored {kept[key]['probe_map']} and {r['probe_map']} in two "
                             "files: not the same protocol")
        kept.setdefault(key, r)
    return list(kept.values())


def report_runs(paths, out_json=None):
    """One table from the JSON files of several sweep (or several ablation) runs of the same protocol, e.g. the
    seeds split over processes or variants run later: the table is made over the union of seeds and variants."""
    payloads = [json.loads(Path(p).read_text()) for p in paths]
    kinds = {p.get("kind") for p in payloads}
    if len(kinds) != 1 or kinds - {"finetune_sweep", "finetune_ablations"}:
        raise ProbeError(f"--report: give JSON files of one kind (sweep or ablations), got {sorted(map(str, kinds))}")
    steps = {p["args"].get("steps") for p in payloads}
    frames = {tuple(p["held_out_frames"]) for p in payloads}
    drawn = {(bool(p["args"].get("draw_frames", False)), bool(p["args"].get("augment", False))) for p in payloads}
    if len(steps) != 1 or len(frames) != 1 or len(drawn) != 1:
        raise ProbeError("--report: the files differ in --steps, in their held-out frames, in --draw_frames or in "
                         "--augment")
    check_provenance(paths, payloads)
    records = _unique_runs(r for p in payloads for r in p["runs"])
    seeds = sorted({r["seed"] for r in records})
    if kinds == {"finetune_sweep"}:
        class_names = list(records[0]["ap"])
        table, summary, _ = sweep_report(records, seeds, class_names, joined_choice(payloads))
    else:
        variants = list(dict.fromkeys(v[0] for p in payloads for v in p["variants"]))
        if any(len({r["seed"] for r in records if r["variant"] == name}) != len(seeds)
               for name in variants + ["random"]):
            raise ProbeError("--report: every variant needs a run at every seed of the files")
        table, summary = ablation_table(records, variants, seeds)
    merged = dict(payloads[0], runs=records, seeds=seeds, summary=summary, merged_from=[str(p) for p in paths])
    if out_json:
        write_json(out_json, merged)
    return table, merged


def joined_choice(payloads):
    """The --best_encoder_lr of the files: the same in every file with random-init runs, and the same pre-trained
    rate in all (a file of pre-trained runs alone may be run before random init's schedule is chosen)."""
    choices = [p["args"].get("best_encoder_lr") for p in payloads]
    with_random = {json.dumps(c, sort_keys=True) for c, p in zip(choices, payloads)
                   if any(r["init"] == "random" for r in p["runs"])}
    pretrained = {json.dumps(c and c["pretrained"]) for c in choices}
    if len(with_random) > 1 or len(pretrained) > 1:
        raise ProbeError(f"--report: the files were run with different --best_encoder_lr: "
                         f"{sorted(json.dumps(c, sort_keys=True) for c in choices)}")
    return json.loads(with_random.pop()) if with_random else choices[0]


def check_provenance(paths, payloads):
    """Refuse files whose checkpoint, held-out data or labelled data differ (by SHA-256 and path)."""
    for key in SHARED_PROVENANCE:
        values = {}
        for path, payload in zip(paths, payloads):
            value = payload.get("provenance", {}).get(key)
            if key == "ckpt_sha256" and value is None:
                continue  # a file of random-init runs alone names no checkpoint
            values.setdefault(value, []).append(str(path))
        if len(values) > 1:
            listed = "; ".join(f"{v}: {', '.join(p)}" for v, p in values.items())
            raise ProbeError(f"--report: the files differ in {key} ({listed}): runs of other data or another "
                             "checkpoint are not joined")


def main(argv):
    parser = argparse.ArgumentParser(description="one table from fine-tuning runs split over processes")
    parser.add_argument("--report", nargs="+", required=True, metavar="JSON")
    parser.add_argument("--json", default=None, help="also write the merged runs here")
    args = parser.parse_args(argv)
    try:
        table, merged = report_runs(args.report, args.json)
    except (ProbeError, FileNotFoundError, KeyError, ValueError) as err:
        raise SystemExit(f"probe: --report: {err}")
    print(table, flush=True)
    return merged


def write_json(path, payload):
    """The JSON file written whole or not at all (a temp file, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    tmp.replace(path)
