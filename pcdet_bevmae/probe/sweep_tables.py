"""The sweep's tables: each init's score per number of labelled frames, their paired difference over seeds, and
the encoder-lr grid of a validation run with the rate it chooses per init (`tools/probe.py --finetune`, --report).

Pairings: with one encoder lr per init, pre-trained against random init; with a grid (validation), the grid, the
choice per init (the highest mean over points of the first metric, box AP when the runs have it) and two pairings,
"same rate" (both at the pre-trained init's choice) and "each at its best"; a test run given the choice
(--best_encoder_lr) prints those two pairings and chooses nothing.
"""
from pathlib import Path

import numpy as np

from .errors import ProbeError
from .stats import mean_interval, nan_mean, paired_interval


def class_map(record, name):
    aps = [v for v in record["ap"][name].values()]
    return float(np.mean(aps)) if not any(v is None or np.isnan(v) for v in aps) else float("nan")


def fmt_mean_sd(mean, sd):
    return f"{mean:.3f} ± {sd:.3f}"


def fmt_ci(mean, low, high):
    return f"{mean:+.3f} [{low:+.3f}, {high:+.3f}]"


# ----------------------------------------------------------------------------- sweep

METRICS = {"box_map": "box AP (BEV rotated IoU 0.5 vehicles / 0.3 small classes, mean over classes)",
           "probe_map": "centre-distance AP (mean of AP@1m and AP@2m over classes)"}


def setting_of(record):
    """(encoder lr, steps) of a run (None for what files written before the lr grid do not record)."""
    return record.get("encoder_lr"), record.get("steps")


def _order(setting):
    return tuple(-1 if v is None else v for v in setting)


def metrics_of(records):
    """The metrics every run has, detection first."""
    return [m for m in METRICS if records and all(m in r and r[m] is not None for r in records)]


def class_score(record, name, metric):
    if metric == "box_map":
        value = record["box_ap"][name]
        return float("nan") if value is None else float(value)
    return class_map(record, name)


def _fmt_rate(setting):
    rate, steps = setting
    text = "lr/10 (default)" if rate is None else f"{rate:g}"
    return text if steps is None else f"{text}, {steps} steps"


def arm(records, init, point, setting):
    return {r["seed"]: r for r in records if r["init"] == init and r["point"] == point and setting_of(r) == setting}


def single_rate(records, init):
    settings = sorted({setting_of(r) for r in records if r["init"] == init}, key=_order)
    if len(settings) != 1:
        raise ProbeError(f"{init} runs at (encoder lr, steps) {settings}: name the ones to pair (--best_encoder_lr)")
    return settings[0]


def sweep_table(records, points, seeds, class_names, metric="probe_map", rates=None):
    """The paired table of one metric: pre-trained at rates[0] against random init at rates[1] (default: the one
    rate each init ran at)."""
    rates = rates or (single_rate(records, "pretrained"), single_rate(records, "random"))
    rows = []
    head = (f"{'frames':>6s}  {'pre-trained':>15s}  {'random':>15s}  {'difference [95 % CI]':>26s}  {'wins':>5s}  "
            + "  ".join(f"{'d ' + name:>11s}" for name in class_names))
    rows.append(head)
    rows.append("-" * len(head))
    summary = []
    for n in points:
        pre, rnd = arm(records, "pretrained", n, rates[0]), arm(records, "random", n, rates[1])
        if set(pre) != set(rnd):
            raise ProbeError(f"{n} labelled frames: pre-trained runs at seeds {sorted(pre)}, random init at "
                             f"{sorted(rnd)}: the paired difference needs both at every seed")
        point_seeds = [s for s in seeds if s in pre]   # a point run later may have fewer seeds (--report)
        if not point_seeds:
            continue
        a = [pre[s][metric] for s in point_seeds]
        b = [rnd[s][metric] for s in point_seeds]
        pm, psd, plo, phi = mean_interval(a)
        rm, rsd, rlo, rhi = mean_interval(b)
        dm, dsd, dlo, dhi = paired_interval(a, b)
        wins = sum(x > y for x, y in zip(a, b))
        per_class = [nan_mean([class_score(pre[s], c, metric) - class_score(rnd[s], c, metric) for s in point_seeds])
                     for c in class_names]
        frames = pre[point_seeds[0]]["train_frames"]
        rows.append(f"{frames:>6d}  {fmt_mean_sd(pm, psd):>15s}  {fmt_mean_sd(rm, rsd):>15s}  {fmt_ci(dm, dlo, dhi):>26s}  "
                    f"{f'{wins}/{len(point_seeds)}':>5s}  " + "  ".join(f"{v:>+11.3f}" for v in per_class))
        summary.append({"train_frames": frames, "pretrained": [pm, psd, plo, phi], "random": [rm, rsd, rlo, rhi],
                        "difference": [dm, dsd, dlo, dhi], "wins": wins, "metric": metric,
                        "encoder_lr": [v[0] for v in rates], "steps": [v[1] for v in rates], "class_difference": dict(zip(class_names, per_class)),
                        "seeds": point_seeds})
        if all("loss_last" in a_[s] for a_ in (pre, rnd) for s in point_seeds):
            summary[-1]["loss_last"] = [nan_mean([a_[s]["loss_last"] for s in point_seeds]) for a_ in (pre, rnd)]
    rows.append(f"{METRICS[metric]}, mean ± sd over seeds {list(seeds)} (those a point has, as its wins count); "
                "difference = pre-trained - random paired by seed, 95 % t-interval; wins = seeds where pre-trained "
                f"is higher; d CLASS = mean paired difference of that class's score; encoder lr pre-trained "
                f"{_fmt_rate(rates[0])}, random {_fmt_rate(rates[1])}")
    return "\n".join(rows), summary


def rate_grid(records, points, metric):
    """{init: {rate: (mean over points of the mean over seeds, [per-point means])}} of a validation grid."""
    out = {}
    for init in sorted({r["init"] for r in records}, key=("pretrained", "random").index):
        for rate in sorted({setting_of(r) for r in records if r["init"] == init}, key=_order):
            per_point = [nan_mean([r[metric] for r in arm(records, init, n, rate).values()]) for n in points]
            out.setdefault(init, {})[rate] = (nan_mean(per_point), per_point)
    return out


def choose_rates(grid):
    """Per init the encoder lr with the highest validation score (mean over points); ties go to the lower lr."""
    return {init: max(sorted(rates, key=_order), key=lambda v: rates[v][0]) for init, rates in grid.items()}


def grid_table(grid, points, metric, choose=True):
    lines = [f"{METRICS[metric]} per encoder lr (mean over seeds at each number of labelled frames)",
             f"{'init':<11s}  {'encoder lr':>15s}  " + "  ".join(f"{f'n={n}':>7s}" for n in points)
             + f"  {'mean':>7s}"]
    chosen = choose_rates(grid) if choose else {}
    for init, rates in grid.items():
        for rate, (mean, per_point) in rates.items():
            mark = "  <- chosen" if init in chosen and chosen[init] == rate else ""
            lines.append(f"{init:<11s}  {_fmt_rate(rate):>15s}  " + "  ".join(f"{v:>7.3f}" for v in per_point)
                         + f"  {mean:>7.3f}{mark}")
    return "\n".join(lines), chosen


def sweep_report(records, seeds, class_names, best=None):
    """The sweep's tables, each metric: one pairing when each init ran at one encoder lr; with several (a
    validation grid) the grid, the choice and the pairings "same rate" (both at the pre-trained init's choice) and
    "each at its best"; with `best` ({init: rate}, the validation's choice given to a test run) those two
    pairings at the given rates. Returns (text, summary {metric: {pairing: rows}}, the choice or None)."""
    points = sorted({r["point"] for r in records}, key=lambda v: -1 if v is None else v)
    metrics = metrics_of(records) or ["probe_map"]
    if {r["init"] for r in records} != {"pretrained", "random"}:  # one init's runs: its scores, nothing paired
        texts = [grid_table(rate_grid(records, points, m), points, m, choose=False)[0] for m in metrics]
        return "\n\n".join(texts), {}, None
    several = any(len({setting_of(r) for r in records if r["init"] == i}) > 1 for i in ("pretrained", "random"))
    texts, summary, chosen = [], {}, None
    if several and best is None:
        grid_text, chosen = grid_table(rate_grid(records, points, metrics[0]), points, metrics[0])
        texts.append(grid_text)
        texts.append("chosen on these frames (pass to the test run): --best_encoder_lr "
                     + ",".join(f"{init}={setting[0]:g}" for init, setting in chosen.items() if setting[0] is not None))
        pairings = {"same rate": (chosen["pretrained"], chosen["pretrained"]),
                    "each at its best": (chosen["pretrained"], chosen["random"])}
    elif best is not None:
        steps = single_rate([r for r in records if r["init"] == "pretrained"], "pretrained")[1]
        mine = (best["pretrained"], steps)
        pairings = {"same rate": (mine, mine),
                    "each at its best": (mine, (best["random"], best.get("random_steps") or steps))}
    else:
        pairings = {"": None}
    for metric in metrics:
        for name, rates in pairings.items():
            if name == "each at its best" and rates[0] == rates[1]:
                continue
            table, rows = sweep_table(records, points, seeds, class_names, metric, rates)
            texts.append((f"[{name}] " if name else "") + f"{metric}:\n{table}")
            summary.setdefault(metric, {})[name or "paired"] = rows
    return "\n\n".join(texts), summary, chosen


def _frames_axis(axis, frames, ylabel, title):
    axis.set_xscale("log", base=2)
    axis.set_xticks(frames, [str(v) for v in frames])
    axis.set_xlabel("labelled frames (fine-tuning)")
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend()


def plot_sweep(summary, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [s["train_frames"] for s in summary]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, color, label in (("pretrained", "tab:blue", "BEV-MAE pre-trained"), ("random", "tab:orange",
                                                                                   "random init")):
        mean = [s[key][0] for s in summary]
        ax.plot(x, mean, "o-", color=color, label=label)
        ax.fill_between(x, [s[key][2] for s in summary], [s[key][3] for s in summary], color=color, alpha=0.2)
    _frames_axis(ax, x, "probe_map on held-out frames", "fine-tuned: mean over seeds, 95 % interval")
    d = [s["difference"] for s in summary]
    bx.axhline(0, color="black", lw=0.8)
    bx.plot(x, [v[0] for v in d], "o-", color="tab:green", label="pre-trained - random (paired)")
    bx.fill_between(x, [v[2] for v in d], [v[3] for v in d], color="tab:green", alpha=0.2, label="95 % interval")
    _frames_axis(bx, x, "probe_map difference", "paired difference")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
