"""The data check `tools/train.py` runs before it writes or trains anything.

`check_data(data_cfg, root_dir)` builds the dataset (so a missing or unreadable DATA_PATH, an empty folder, missing
infos or a wrong key stop here), reads the channel count of every scan of each folder dataset without loading
the points (the `.npy` header; a `.bin` file's size, which shows a mismatch when it is not a multiple of the
expected column count), and prepares the first few samples. Any problem raises one `DataError` whose message
names the file or key, what was found, what the config expects and the setting that fixes it. A `.bin` size that
fits the expected count may fit others too (12000 values are 3000 rows of 4 or 2400 of 5): up to 32 `.bin` files
spread over the folder are also read (their first 1024 rows), and their values decide (`bin_layout_from_values`).

Files that are damaged rather than of another layout (an unreadable `.npy` header, a `.bin` size that is not a
whole number of float32 values, an empty file) are left to training, which replaces and counts bad samples.
"""
from collections import Counter
from pathlib import Path

import numpy as np

from ..config import ConfigError
from .dataset import BadSampleError

FLOAT_BYTES = 4
PROBE_SAMPLES = 5
BIN_CANDIDATES = range(3, 9)  # column counts named for a .bin file that does not fit the expected one
CONTENT_CHECKS = 32  # .bin files (spread over the folder) whose first values are read for the layout
CONTENT_ROWS = 1024
CONTENT_RATIO = 5.0


class DataError(ConfigError):
    """The data does not fit the config (or cannot be read); the message is one line naming the fix."""


def npy_shape(path):
    """Shape and dtype from a .npy header (nothing else is read), or None when the header is unreadable."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            reader = {(1, 0): np.lib.format.read_array_header_1_0,
                      (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if reader is None:
                return None
            shape, _, dtype = reader(f)
            return tuple(shape), dtype
    except (OSError, ValueError, EOFError):
        return None


def row_steps(path, counts, rows=CONTENT_ROWS):
    """{count: median step between consecutive rows' x, y, z} of a `.bin` file's first values read as `count`
    columns (None where fewer than 16 rows).

    A lidar driver writes points in firing order, so, read with the right column count, consecutive points lie
    centimetres apart, and with a wrong one each row's x, y, z come from different columns (metres apart)."""
    values = np.fromfile(path, dtype=np.float32, count=rows * max(counts)).astype(np.float64)
    steps = {}
    for count in counts:
        table = values[:len(values) // count * count].reshape(-1, count)[:rows, :3]
        d = np.abs(np.diff(table, axis=0)).sum(axis=1) if len(table) >= 16 else np.zeros(0)
        d = d[np.isfinite(d)]
        steps[count] = float(np.median(d)) if len(d) else None
    return steps


def bin_layout_from_values(path, expected, rows=CONTENT_ROWS):
    """(count, ratio) when a `.bin` file's first values read as `count` columns rather than `expected`, else
    (None, None): another count (not a multiple of `expected`) must give CONTENT_RATIO times shorter steps between
    consecutive points (`row_steps`). Scans stored in no particular order give no verdict."""
    others = [c for c in BIN_CANDIDATES if c != expected and c % expected]
    steps = row_steps(path, [expected] + others, rows)
    own = steps[expected]
    if not own:
        return None, None
    for count in others:
        if steps[count] is not None and steps[count] * CONTENT_RATIO < own:
            return count, own / max(steps[count], 1e-12)
    return None, None


def likely_count(path, fits, read_values):
    """The likeliest column count of a `.bin` file among the counts its size fits: multiples of another fit left
    out, then the one its values clearly prefer (when read), else 4, else the smallest."""
    basic = [c for c in fits if not any(c != d and c % d == 0 for d in fits)]
    if len(basic) > 1 and read_values:
        steps = row_steps(path, basic)
        if all(v is not None for v in steps.values()):
            best = min(steps, key=steps.get)
            if all(steps[best] * CONTENT_RATIO < v for c, v in steps.items() if c != best):
                return best
    return 4 if 4 in basic else basic[0]


def scan_channels(path, expected, read_values=False, resolve=None):
    """(channels, note) of one scan against `expected` columns.

    channels: the file's column count (`.npy`); for a `.bin`, `expected` when its size fits it (and, with
    read_values, its first values do not read better as another count), else the likeliest other count (with
    `resolve`, default read_values, chosen by its values among several); None for a damaged file (left to
    training). note: a description of a mismatch.
    """
    path = Path(path)
    if path.suffix == ".npy":
        header = npy_shape(path)
        if header is None:
            return None, None
        shape, dtype = header
        if dtype.kind not in "fiu":
            return -1, f"holds {dtype} values, not numbers"
        if len(shape) != 2:
            return -1, f"has shape {shape}, not [points, columns]"
        return shape[1], None if shape[1] == expected else f"has {shape[1]} channels"
    size = path.stat().st_size
    if size == 0 or size % FLOAT_BYTES:
        return None, None
    floats = size // FLOAT_BYTES
    if floats % expected == 0:
        if not read_values:
            return expected, None
        count, ratio = bin_layout_from_values(path, expected)
        if count is None:
            return expected, None
        return count, (f"has {count} channels by its values ({floats} float32 values: they also divide into "
                       f"{expected} columns, but consecutive points lie {ratio:.0f}x closer read as {count})")
    fits = [c for c in BIN_CANDIDATES if floats % c == 0]
    if not fits:
        return -1, (f"holds {floats} float32 values, which divide into no column count from {BIN_CANDIDATES[0]} to "
                    f"{BIN_CANDIDATES[-1]}")
    likely = likely_count(path, fits, read_values if resolve is None else resolve)
    others = [str(c) for c in fits if c != likely]
    also = f"; they also divide into {' or '.join(others)} columns" if others else ""
    return likely, f"has {likely} channels ({floats} float32 values{also})"


def suggest_columns(count, src, where="DATA_CONFIG"):
    """How to name a `count`-column file's columns: the config's own names, cut or extended, as a `--set` (or, for a
    source of a CombinedDataset, as the source's key)."""
    names = ",".join(list(src[:count]) + [f"col{i}" for i in range(len(src), count)])
    return f"--set {where}.COLUMNS {names}" if where == "DATA_CONFIG" else f"{where}.COLUMNS: [{names}]"


def check_folder_channels(files, root, src, where="DATA_CONFIG"):
    """Every scan's channel count against len(src); raises DataError naming the first file that does not fit."""
    expected = len(src)
    counts, bad = Counter(), []
    bins = [i for i, path in enumerate(files) if Path(path).suffix == ".bin"]
    spread = np.linspace(0, len(bins) - 1, min(CONTENT_CHECKS, len(bins))).round().astype(int) if bins else []
    to_read = {bins[k] for k in spread}
    misfits_to_read = CONTENT_CHECKS
    for i, path in enumerate(files):
        channels, note = scan_channels(path, expected, read_values=i in to_read, resolve=misfits_to_read > 0)
        if channels is None:
            continue
        misfits_to_read -= note is not None
        if Path(path).suffix == ".bin" and note is None and i not in to_read:
            continue  # its size fits, its values unread: no evidence either way for the folder's layout
        counts[channels] += 1
        if note is not None:
            bad.append((path, channels, note))
    if not bad:
        return dict(counts)
    path, channels, note = bad[0]
    rel = Path(path).relative_to(root) if Path(path).is_relative_to(root) else path
    head = f"{where}.DATA_PATH {root}: {rel} {note}, the config expects {expected} columns {list(src)}"
    if channels < 0:
        raise DataError(f"{head}; rewrite it as float32 [points, columns] or move it out of the folder")
    seen = ", ".join(f"{n} with {c}" if c >= 0 else f"{n} unusable" for c, n in sorted(counts.items()))
    layouts = [c for c in counts if c >= 0]
    if len(layouts) == 1:
        raise DataError(f"{head}; name the files' {channels} columns with {suggest_columns(channels, src, where)}")
    majority = max(layouts, key=lambda c: (counts[c], c == expected))
    if channels != majority:
        fix = (f"move {rel} and the other scans that are not {majority}-channel out of the folder (scans: "
               f"{seen} channels)")
        if majority != expected:
            fix += f", then name the {majority} columns with {suggest_columns(majority, src, where)}"
    else:
        fix = (f"the folder mixes layouts (scans: {seen} channels): keep one layout under DATA_PATH, then name its "
               f"columns with {suggest_columns(majority, src, where)}")
    raise DataError(f"{head}; {fix}")


def _one_line(err):
    text = str(err) if isinstance(err, (ValueError, OSError)) else f"{type(err).__name__}: {err}"
    return " ".join(text.split())


def _folders(dataset):
    """(dataset, where) of every folder reader in `dataset` (itself, or the sources of a CombinedDataset)."""
    from .folder import FolderDataset

    if isinstance(dataset, FolderDataset):
        return [(dataset, "DATA_CONFIG")]
    return [(source, f"DATA_CONFIG.SOURCES[{i}]") for i, source in enumerate(getattr(dataset, "sources", []))
            if isinstance(source, FolderDataset)]


def check_data(data_cfg, root_dir=None, training=True, class_names=()):
    """Raise DataError (one line) if the training data cannot be read as the config says; returns the dataset."""
    from . import build_dataset

    try:
        dataset = build_dataset(data_cfg, list(class_names), training=training, logger=None, root_dir=root_dir)
    except DataError:
        raise
    except (OSError, ValueError, KeyError, AttributeError) as err:
        raise DataError(_one_line(err)) from None
    for folder, where in _folders(dataset):
        check_folder_channels(folder.all_files, folder.root_path, folder.columns, where)
    if len(dataset) == 0:
        raise DataError(f"DATA_CONFIG ({data_cfg.get('DATASET')}): no frames to train on")
    reasons = []
    for index in range(min(PROBE_SAMPLES, len(dataset))):
        try:
            dataset.read_prepared(index)
            return dataset
        except BadSampleError as err:
            reasons.append(str(err))
    raise DataError(f"the first {len(reasons)} samples cannot be used, e.g. {reasons[0]}; check DATA_PATH, "
                    "POINT_CLOUD_RANGE (the scans' frame and units) and the columns")
