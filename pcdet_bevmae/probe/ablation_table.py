"""The ablations' table: each variant against random init, and the paper's comparisons (paper_ablations.csv) as
paired differences with their intervals, beside the sign the paper's tables give."""
import csv
import functools
from pathlib import Path

from .stats import mean_interval, paired_interval
from .sweep_tables import fmt_ci, fmt_mean_sd

# The paper's comparisons (Tables 4-7, Waymo L2 mAP after fine-tuning on 20 % of the labels), one a row: the
# comparison, variants a and b (make probe-ablations' names: `full` the shipped default, each other one switch of
# it, cfgs/demo/ablations/; `random` no pre-training), the paper's mAP of a and of b, and where the paper has them.
PAPER_TABLE = Path(__file__).with_name("paper_ablations.csv")


@functools.lru_cache(maxsize=None)
def paper_comparisons():
    """The rows of PAPER_TABLE, in its order: (comparison, a, b, paper's mAP of a, of b, note)."""
    with open(PAPER_TABLE, newline="", encoding="utf-8") as f:
        return tuple((row["comparison"], row["a"], row["b"], float(row["paper_a"]), float(row["paper_b"]),
                      row["note"]) for row in csv.DictReader(f))


def ablation_table(records, variants, seeds):
    by = {}
    for r in records:
        by.setdefault(r["variant"], {})[r["seed"]] = r["probe_map"]
    values = {name: [by[name][s] for s in seeds] for name in by}
    lines = []
    head = f"{'variant':<16s}  {'probe_map':>15s}  {'- random [95 % CI]':>26s}  {'wins':>5s}"
    lines.append(head)
    lines.append("-" * len(head))
    summary = {"variants": {}, "comparisons": []}
    for name in list(variants) + ["random"]:
        m, sd, lo, hi = mean_interval(values[name])
        row = f"{name:<16s}  {fmt_mean_sd(m, sd):>15s}"
        entry = {"probe_map": [m, sd, lo, hi]}
        if name != "random":
            dm, dsd, dlo, dhi = paired_interval(values[name], values["random"])
            wins = sum(x > y for x, y in zip(values[name], values["random"]))
            row += f"  {fmt_ci(dm, dlo, dhi):>26s}  {f'{wins}/{len(seeds)}':>5s}"
            entry["minus_random"] = [dm, dsd, dlo, dhi]
        lines.append(row)
        summary["variants"][name] = entry
    lines.append("")
    head = f"{'comparison (a - b)':<42s}  {'paper L2 mAP a - b':>20s}  {'here [95 % CI]':>26s}  direction"
    lines.append(head)
    lines.append("-" * len(head))
    for label, a, b, pa, pb, note in paper_comparisons():
        if a not in values or b not in values:
            continue
        dm, dsd, dlo, dhi = paired_interval(values[a], values[b])
        paper = pa - pb
        agree = dm != 0 and (dm > 0) == (paper > 0)
        sure = dlo > 0 or dhi < 0
        verdict = ("no difference" if dm == 0 else "agrees" if agree else "opposite") + (
            " (interval excludes 0)" if sure else " (interval spans 0)")
        lines.append(f"{label:<42s}  {f'{paper:+.2f} ({pa:.2f}/{pb:.2f})':>20s}  {fmt_ci(dm, dlo, dhi):>26s}  "
                     f"{verdict}")
        summary["comparisons"].append({"comparison": label, "a": a, "b": b, "paper": [pa, pb, note],
                                       "here": [dm, dsd, dlo, dhi], "agrees": bool(agree),
                                       "interval_excludes_zero": bool(sure)})
    first = variants[0] if variants else None
    for name in variants[1:]:
        dm, dsd, dlo, dhi = paired_interval(values[name], values[first])
        wins = sum(x > y for x, y in zip(values[name], values[first]))
        lines.append(f"{name + ' - ' + first:<42s}  {'':>20s}  {fmt_ci(dm, dlo, dhi):>26s}  wins {wins}/{len(seeds)}")
        summary["comparisons"].append({"comparison": f"{name} - {first}", "a": name, "b": first,
                                       "here": [dm, dsd, dlo, dhi], "wins": wins})
    lines.append(f"probe_map after fine-tuning, mean ± sd over seeds {list(seeds)}; differences paired by seed with "
                 "95 % t-intervals; paper: Waymo L2 mAP at 20 % of the labels (Tables 4, 6, 7; 90 % against its 80 % "
                 "row)")
    return "\n".join(lines), summary
