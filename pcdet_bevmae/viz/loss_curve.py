"""The loss curve of a training run, read back from its TensorBoard event files (no TensorFlow, no tensorboard).

An event file is a TFRecord file of `Event` messages; the scalars sit in Event.summary.value[] as (tag,
simple_value) at Event.step. Only those fields are decoded: Event {2: step (varint), 5: summary}, Summary
{1: value (repeated)}, Value {1: tag (string), 2: simple_value (float32)}.
"""
import struct
from pathlib import Path

import numpy as np

from ..records.tfrecord import read_records
from ..records.wire import WireError, fields as _fields


class EventFileError(ValueError):
    """An event file whose messages cannot be decoded."""


def _scalars_of_event(data):
    step, values = 0, []
    for number, wire, value in _fields(data):
        if number == 2 and wire == 0:
            step = value
        elif number == 5 and wire == 2:
            for vnum, vwire, item in _fields(value):
                if vnum != 1 or vwire != 2:
                    continue
                fields = {n: v for n, w, v in _fields(item) if (n, w) in ((1, 2), (2, 5))}
                if 1 in fields and 2 in fields:
                    values.append((fields[1].decode("utf-8", "replace"), struct.unpack("<f", fields[2])[0]))
    return step, values


def read_scalars(run_dir, tag):
    """(steps int64 [N], values float64 [N]) of one scalar tag over every event file under `run_dir` (sorted by
    step; a step written twice, as after a resume, keeps its last value)."""
    files = sorted(Path(run_dir).rglob("events.out.tfevents.*"))
    if not files:
        raise FileNotFoundError(f"{run_dir}: no TensorBoard event files (events.out.tfevents.*) under it")
    by_step = {}
    for path in files:
        try:
            for record in read_records(path):
                step, values = _scalars_of_event(record)
                for name, value in values:
                    if name == tag:
                        by_step[step] = value
        except (WireError, ValueError) as err:
            if not by_step:
                raise EventFileError(f"{path}: {err}") from err
            # a run still writing leaves a partial last record: keep what came before it
    steps = np.array(sorted(by_step), dtype=np.int64)
    return steps, np.array([by_step[s] for s in steps], dtype=np.float64)


def window_means(steps, values, windows=10):
    """[(first step, last step, mean)] over `windows` consecutive, equal-count windows of the curve."""
    edges = np.linspace(0, len(values), windows + 1).round().astype(int)
    return [(int(steps[a]), int(steps[b - 1]), float(values[a:b].mean()))
            for a, b in zip(edges[:-1], edges[1:]) if b > a]
