"""This project's pre-training step against the official BEV-MAE code and against the bare encoder.

    python benchmarks/official_compare.py --official_src DIR [--points DIR] [--batch_size 2] [--steps 5]
        [--rounds 2] [--threads 2] [--device cpu|cuda]

DIR is a checkout of the official code (`git clone https://github.com/VDIGPKU/BEV-MAE`); it is imported from
there at run time, nothing of it is part of this project. Three implementations run in separate processes, one
after the other, `--rounds` times over (official, ours, encoder, official, ours, ...), on the same frames with
the same thread count:

- official: the fork's own pre-training model (`BEV_MAE` with `BEV_MAE_res`), built from its own config
  (`tools/cfgs/waymo_models/bevmae_waymo_voxel_20ep.yaml`), its own data processing (point feature encoding,
  shuffle, voxelization plus the 0.8 m BEV target voxelization, its collate), its own optimizer
  (`tools/train_utils/optimization`, adam_onecycle); its config has no range-mask step (the voxelizer drops
  out-of-range points), and its mask draw and shuffle use the global numpy / torch generators, seeded once;
- ours: this project's model from `--cfg_file` (default `cfgs/waymo/bevmae_pretrain.yaml`), with its data
  processing (encoding, range mask, shuffle, voxelization, BEV-MAE masking and targets) and optimizer;
- encoder: the stock encoder of that config (VoxelResBackBone8x after the VFE) on the same voxels, nothing masked,
  with the sum of its output features as the loss and the same optimizer over its parameters.

Every timed step is the same sequence: data processing from the raw points of the batch's frames (already read
from disk, no augmentation), collate, copy to the device, forward, loss, backward, gradient clipping, optimizer
step. Each process does `--warmup` untimed steps, then `--steps` timed ones, and reports each step's wall time
and the process's peak memory (peak RSS on CPU, max allocated on CUDA) as well as each step's own peak growth.
Voxel size, range and voxel limits of the official config are set to ours where they differ (the shipped ones
are the same; differences are printed).

Frames: `.npy` / `.bin` scans (x, y, z, intensity, elongation) from `--points`, the first 2 x batch_size of them;
without it, Waymo-sized ray-cast scans are generated (`pcdet_bevmae.demo.write_folder`).

Output: one table (median, min and max of each figure over all timed steps or processes) and, last, the line
`official_over_ours=X ours_over_encoder=Y official_over_encoder=Z mem_official_over_ours=W`
(ratios of the median step times and of the median process peak memory; `n/a` without the official run).

What the harness does to run the official code (in its child process only; nothing is changed on disk):
- `pcdet.ops.*` (the compiled CUDA extensions: roiaware_pool3d, iou3d_nms, pointnet2, roipoint_pool3d) are
  replaced by empty stub modules. The fork's package imports them at module level for detection heads, box
  utilities and datasets; the pre-training path (MeanVFE, BEV_MAE_res, its losses) calls none of them. Any call
  into a stub raises an error that names it.
- Third-party modules the fork imports at module level but which are not installed (for example SharedArray,
  scipy, scikit-image, scikit-learn, pyransac3d, PIL, cv2, kornia, torch_scatter) are stubbed the same way, only
  when not importable and only for imports made by files under DIR; the child lists what it stubbed. None of
  them is used by the pre-training step (the RANSAC ground removal belongs to the `_dbscan` variant, not run).
- `pcdet_bevmae.backends.spconv_cpu.apply()` first, this project's spconv CPU patch (CPU backward without a CUDA
  driver, the scatter-add race, contiguous gradients), which the package itself applies only in its own models'
  forward; spconv is imported by the fork as
  `spconv.pytorch`, so the fork's encoder runs on spconv 2.x unchanged. Any other `pcdet` on the path is
  dropped so that DIR's is the one imported.
- On CPU only: `BEV_MAE_res.unshuffle` (PixelUnshuffle(8) on the 5-D dense mask and count grids) is replaced
  by the same PixelUnshuffle applied to the input viewed as 4-D. Torch's CPU kernel rejects those 5-D tensors
  ("Unsupported memory format"); the result is identical element for element. This is the only runtime shim.
- The fork's `load_data_to_gpu` (`.cuda()`) is replaced by the same float32 conversion onto `--device`.
- Batch size 1 makes the official model fail (its `squeeze()` drops the batch dimension); use 2 or more.
"""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_common import add_threads_arg, load_warning, pin_threads, ratio, spread, thread_env  # noqa: E402

KINDS = ("official", "ours", "encoder")
OFFICIAL_URL = "https://github.com/VDIGPKU/BEV-MAE"
OFFICIAL_CFG = "tools/cfgs/waymo_models/bevmae_waymo_voxel_20ep.yaml"
RESULT_TAG = "OFFICIAL_COMPARE_RESULT "
SCAN_SUFFIXES = (".bin", ".npy")
MIB = 2 ** 20


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--official_src", default=None, help="checkout of github.com/VDIGPKU/BEV-MAE")
    parser.add_argument("--official_cfg", default=OFFICIAL_CFG, help="the official pre-training config, in DIR")
    parser.add_argument("--cfg_file", default="cfgs/waymo/bevmae_pretrain.yaml", help="this project's config")
    parser.add_argument("--points", default=None, help="folder of .npy/.bin scans; default: generated ones")
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="timed steps per process")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps per process, before the timed ones")
    parser.add_argument("--rounds", type=int, default=2, help="processes per implementation, interleaved")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    add_threads_arg(parser)
    parser.add_argument("--child", choices=KINDS, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--frames_dir", default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def scan_files(folder, count):
    """The first `count` scans of a folder (searched recursively, sorted), the same list in every process."""
    files = sorted(p for p in Path(folder).rglob("*") if p.suffix in SCAN_SUFFIXES and p.is_file())
    if not files:
        raise FileNotFoundError(f"no {SCAN_SUFFIXES} scans under {folder}")
    return files[:count]


def repo_path(path):
    path = Path(path)
    return path if path.is_absolute() or path.exists() else REPO / path


# ----------------------------------------------------------------------------------------------------------
# Child processes: one implementation each, printing one JSON result line


def run_steps(step, batches, warmup, steps, device):
    from bench_common import Meter
    meter = Meter(device)
    times, growth = [], []
    for i in range(warmup + steps):
        seconds, grown = meter(lambda: step(batches[i % len(batches)], i))
        if i >= warmup:
            times.append(seconds)
            growth.append(grown)
    return {"times": times, "step_peak": growth, "process_peak": meter.process_peak}


def to_device(batch, device):
    """The fork's load_data_to_gpu onto `device`: every ndarray but frame_id / metadata / calib as float32."""
    import numpy as np
    import torch
    for key, val in batch.items():
        if isinstance(val, np.ndarray) and key not in ("frame_id", "metadata", "calib"):
            batch[key] = torch.from_numpy(val).float().to(device)
    return batch


def geometry_of(data_cfg):
    vox = next(s for s in data_cfg.DATA_PROCESSOR if s.NAME == "transform_points_to_voxels")
    return {"POINT_CLOUD_RANGE": list(data_cfg.POINT_CLOUD_RANGE), "VOXEL_SIZE": list(vox.VOXEL_SIZE),
            "MAX_POINTS_PER_VOXEL": vox.MAX_POINTS_PER_VOXEL,
            "MAX_NUMBER_OF_VOXELS": dict(vox.MAX_NUMBER_OF_VOXELS)}


def load_our_cfg(cfg_file):
    from pcdet_bevmae.schema import load_config
    return load_config(str(repo_path(cfg_file)), validate=False)


def child_official(args, frames, device):
    import numpy as np
    import torch
    from pcdet_bevmae.backends import spconv_cpu
    spconv_cpu.apply()  # the fork's encoder runs spconv on the CPU outside this package's models
    src = Path(args.official_src).resolve()
    ours = geometry_of(load_our_cfg(args.cfg_file).DATA_CONFIG)
    finders = install_stubs(src)
    for name in [m for m in sys.modules if m == "pcdet" or m.startswith("pcdet.")]:
        del sys.modules[name]
    sys.path[:0] = [str(src), str(src / "tools")]
    import numba  # noqa: F401  (real numba, imported before any stub can shadow its optional scipy)
    from pcdet.config import cfg, cfg_from_yaml_file
    from pcdet.datasets.dataset import DatasetTemplate
    from pcdet.models import build_network
    from train_utils.optimization import build_optimizer

    cwd = os.getcwd()
    os.chdir(src / "tools")  # the fork resolves _BASE_CONFIG_ against the working directory
    try:
        cfg_from_yaml_file(str(src / args.official_cfg), cfg)
    finally:
        os.chdir(cwd)
    changed = align_geometry(cfg.DATA_CONFIG, ours)
    dataset = DatasetTemplate(dataset_cfg=cfg.DATA_CONFIG, class_names=cfg.CLASS_NAMES, training=True,
                              root_path=Path(args.frames_dir), logger=None)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    shims = []
    if device.type == "cpu":
        shims += shim_unshuffle(model)
    model = model.to(device).train()
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    clip = cfg.OPTIMIZATION.GRAD_NORM_CLIP
    losses = {}

    def step(batch_frames, _index):
        samples = []
        for frame_id, points in batch_frames:
            data = {"points": points.copy(), "frame_id": frame_id}
            data = dataset.point_feature_encoder.forward(data)
            samples.append(dataset.data_processor.forward(data))
        batch = to_device(dataset.collate_batch(samples), device)
        optimizer.zero_grad()
        ret, tb_dict, _ = model(batch)
        ret["loss"].mean().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        losses.update(tb_dict)

    np.random.seed(0)
    torch.manual_seed(0)
    result = run_steps(step, batched(frames, args.batch_size), args.warmup, args.steps, device)
    stubbed = sorted({".".join(name.split(".")[:3]) if name.startswith("pcdet.") else name.split(".")[0]
                      for f in finders for name in f.made if name != "pcdet.ops"})
    result.update(stubbed=stubbed, shims=shims, geometry_changed=changed, losses=losses)
    return result


def align_geometry(data_cfg, ours):
    """Set the official voxel size / range / limits to ours where they differ; returns what was changed."""
    from easydict import EasyDict
    changed = []
    theirs = geometry_of(data_cfg)
    if theirs["POINT_CLOUD_RANGE"] != ours["POINT_CLOUD_RANGE"]:
        changed.append(f"POINT_CLOUD_RANGE {theirs['POINT_CLOUD_RANGE']} -> {ours['POINT_CLOUD_RANGE']}")
        data_cfg.POINT_CLOUD_RANGE = list(ours["POINT_CLOUD_RANGE"])
    for step in data_cfg.DATA_PROCESSOR:
        if step.NAME != "transform_points_to_voxels":
            continue
        for key in ("VOXEL_SIZE", "MAX_POINTS_PER_VOXEL", "MAX_NUMBER_OF_VOXELS"):
            if theirs[key] != ours[key]:
                changed.append(f"{key} {theirs[key]} -> {ours[key]}")
                step[key] = EasyDict(ours[key]) if isinstance(ours[key], dict) else ours[key]
    return changed


def shim_unshuffle(model):
    """CPU only: PixelUnshuffle on the fork's 5-D grids, computed on a 4-D view (same values)."""
    import torch
    import torch.nn.functional as F

    class PixelUnshuffle4D(torch.nn.PixelUnshuffle):
        def forward(self, x):
            y = F.pixel_unshuffle(x.reshape(-1, *x.shape[-3:]), self.downscale_factor)
            return y.reshape(*x.shape[:-3], *y.shape[-3:])

    done = []
    for name, module in list(model.named_modules()):
        for child_name, child in list(module.named_children()):
            if type(child) is torch.nn.PixelUnshuffle:
                setattr(module, child_name, PixelUnshuffle4D(child.downscale_factor))
                done.append(f"{name + '.' if name else ''}{child_name}: PixelUnshuffle on a 4-D view (CPU)")
    return done


def install_stubs(src):
    """Stub finders: `pcdet.ops.*` always, missing third-party modules when DIR's files import them."""
    import importlib.abc
    import importlib.machinery
    import types

    root = str(src) + os.sep

    class StubModule(types.ModuleType):
        def __getattr__(self, name):
            if name.startswith("__"):
                raise AttributeError(name)
            full = f"{self.__name__}.{name}"

            def missing(*_args, **_kwargs):
                raise RuntimeError(f"{full} is a stub of benchmarks/official_compare.py (not needed for "
                                   "pre-training, or not installed)")
            missing.__name__ = name
            return missing

    class StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
        def __init__(self, prefixes, missing_only):
            self.prefixes, self.missing_only, self.made = set(prefixes), missing_only, []

        def imported_from_src(self):
            frame = sys._getframe(2)
            while frame is not None and ("importlib" in frame.f_code.co_filename
                                         or frame.f_code.co_filename.startswith("<frozen")):
                frame = frame.f_back
            return frame is not None and os.path.realpath(frame.f_code.co_filename).startswith(root)

        def find_spec(self, fullname, path=None, target=None):
            hit = any(fullname == p or fullname.startswith(p + ".") for p in self.prefixes)
            if not hit and self.missing_only and path is None and self.imported_from_src():
                self.prefixes.add(fullname)
                hit = True
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True) if hit else None

        def create_module(self, spec):
            module = StubModule(spec.name)
            module.__path__ = []
            self.made.append(spec.name)
            return module

        def exec_module(self, module):
            pass

    ops = StubFinder(["pcdet.ops"], missing_only=False)  # first: wins over DIR's own (possibly built) ops
    missing = StubFinder([], missing_only=True)  # last: asked only when nothing else finds a module
    sys.meta_path.insert(0, ops)
    sys.meta_path.append(missing)
    return ops, missing


def batched(frames, batch_size):
    """Consecutive batches of (frame_id, points); frames repeat when there are fewer than one batch."""
    count = max(len(frames) // batch_size, 1)
    return [[frames[(b * batch_size + j) % len(frames)] for j in range(batch_size)] for b in range(count)]


def our_model(args, device):
    from pcdet_bevmae.datasets import build_dataset
    from pcdet_bevmae.engine.optimization import build_optimizer
    from pcdet_bevmae.models import build_network
    cfg = load_our_cfg(args.cfg_file)
    cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.DATA_PATH = args.frames_dir
    cfg.DATA_CONFIG.SAMPLED_INTERVAL = {"train": 1, "test": 1}
    dataset = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    dataset.data_augmentor = None  # no augmentation, as in the official run
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device).train()
    return cfg, dataset, model, build_optimizer


def child_ours(args, frames, device):
    import numpy as np
    import torch
    from pcdet_bevmae.datasets import collate_batch
    from pcdet_bevmae.engine.trainer import load_data_to_device
    from pcdet_bevmae.processor.sample_rng import RNG_KEY, make_rng_key
    cfg, dataset, model, build_optimizer = our_model(args, device)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    clip = cfg.OPTIMIZATION.GRAD_NORM_CLIP
    losses = {}

    def step(batch_frames, index):
        samples = []
        for j, (frame_id, points) in enumerate(batch_frames):
            data = {"points": points.copy(), "frame_id": frame_id, RNG_KEY: make_rng_key(0, index, j)}
            samples.append(dataset.prepare_data(data))
        batch = load_data_to_device(collate_batch(samples), device)
        optimizer.zero_grad(set_to_none=True)
        ret, tb_dict, _ = model(batch)
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        losses.update({k: float(v) for k, v in tb_dict.items() if np.isscalar(v) or torch.is_tensor(v)})

    np.random.seed(0)
    torch.manual_seed(0)
    result = run_steps(step, batched(frames, args.batch_size), args.warmup, args.steps, device)
    result["losses"] = losses
    return result


def child_encoder(args, frames, device):
    import numpy as np
    import torch
    from pcdet_bevmae.datasets import collate_batch
    from pcdet_bevmae.engine.trainer import load_data_to_device
    from pcdet_bevmae.processor.sample_rng import RNG_KEY, make_rng_key
    from pcdet_bevmae.defaults import MASKING_STEPS
    from bench_common import run_processor_steps, step_names
    cfg, dataset, model, build_optimizer = our_model(args, device)
    processor = dataset.data_processor
    mask_name = next(name for name in step_names(processor) if name in MASKING_STEPS.values())
    encoder = torch.nn.Sequential(model.vfe, model.backbone_3d)
    del model
    optimizer = build_optimizer(encoder, cfg.OPTIMIZATION)
    clip = cfg.OPTIMIZATION.GRAD_NORM_CLIP
    voxels = []

    def step(batch_frames, index):
        samples = []
        for j, (frame_id, points) in enumerate(batch_frames):
            data = {"points": points.copy(), "frame_id": frame_id, RNG_KEY: make_rng_key(0, index, j)}
            data = dataset.point_feature_encoder.forward(data)
            data = run_processor_steps(processor, data, stop_before=mask_name)  # voxels only, nothing masked
            data.pop(RNG_KEY, None)
            voxels.append(len(data["voxels"]))
            samples.append(data)
        batch = load_data_to_device(collate_batch(samples), device)
        optimizer.zero_grad(set_to_none=True)
        out = encoder(batch)["encoded_spconv_tensor"]
        out.features.sum().backward()
        torch.nn.utils.clip_grad_norm_(encoder.parameters(), clip)
        optimizer.step()

    np.random.seed(0)
    torch.manual_seed(0)
    result = run_steps(step, batched(frames, args.batch_size), args.warmup, args.steps, device)
    result["voxels_per_frame"] = float(np.median(voxels))
    return result


def child_main(args):
    threads = pin_threads(args.threads)
    import torch
    device = torch.device(args.device)
    from pcdet_bevmae.datasets.io import load_scan
    frames = [(str(p.name), load_scan(p, 5)) for p in scan_files(args.frames_dir, 2 * args.batch_size)]
    run = {"official": child_official, "ours": child_ours, "encoder": child_encoder}[args.child]
    result = run(args, frames, device)
    result.update(kind=args.child, threads=threads, torch_threads=torch.get_num_threads(), device=str(device),
                  points_per_frame=float(sum(len(p) for _, p in frames) / len(frames)))
    print(RESULT_TAG + json.dumps(result), flush=True)


# ----------------------------------------------------------------------------------------------------------
# Parent: launch, collect, print


def launch(kind, args, frames_dir):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, "--frames_dir", frames_dir,
           "--batch_size", str(args.batch_size), "--steps", str(args.steps), "--warmup", str(args.warmup),
           "--threads", str(args.threads), "--device", args.device, "--cfg_file", str(repo_path(args.cfg_file)),
           "--official_cfg", args.official_cfg]
    if args.official_src:
        cmd += ["--official_src", str(Path(args.official_src).resolve())]
    env = thread_env(args.threads)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout.splitlines():
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG):]), None
    tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
    return None, f"{kind} process failed (exit {proc.returncode}):\n{tail}"


def fmt(value, digits):
    return "n/a" if value is None or value != value else f"{value:.{digits}f}"


def report(args, results, frames_dir, notes):
    rows = []
    figures = {}
    for kind in KINDS:
        runs = results.get(kind, [])
        times = [t for r in runs for t in r["times"]]
        peaks = [r["process_peak"] / MIB for r in runs]
        growth = [g / MIB for r in runs for g in r["step_peak"]]
        figures[kind] = (spread(times)[0] if times else None, spread(peaks)[0] if peaks else None)
        rows.append((f"{kind} step s", times, 3))
        rows.append((f"{kind} process peak memory MiB", peaks, 0))
        rows.append((f"{kind} step peak growth MiB", growth, 0))
    first = next((r[0] for k in ("ours", "encoder", "official") for r in [results.get(k)] if r), {})
    mem = "peak RSS" if args.device == "cpu" else "max allocated"
    print(f"official_compare: device {args.device}; threads {args.threads} (torch reports "
          f"{first.get('torch_threads', '?')}); batch {args.batch_size}; {args.steps} timed steps after "
          f"{args.warmup} warm-up per process; {args.rounds} processes per implementation, interleaved; "
          f"frames {frames_dir if args.points else 'generated (demo.write_folder, seed 0)'} ({first.get('points_per_frame', 0):.0f} points, "
          f"{results['encoder'][0]['voxels_per_frame'] if results.get('encoder') else 0:.0f} voxels per frame); "
          f"memory = {mem}")
    for note in notes:
        print(note)
    print("| figure | median | min | max | n |")
    print("|---|---|---|---|---|")
    for name, values, digits in rows:
        med, lo, hi = spread(values) if values else (None, None, None)
        print(f"| {name} | {fmt(med, digits)} | {fmt(lo, digits)} | {fmt(hi, digits)} | {len(values)} |")
    (t_off, m_off), (t_ours, m_ours), (t_enc, _) = figures["official"], figures["ours"], figures["encoder"]
    print(f"official_over_ours={fmt(ratio(t_off, t_ours), 3)} ours_over_encoder={fmt(ratio(t_ours, t_enc), 3)} "
          f"official_over_encoder={fmt(ratio(t_off, t_enc), 3)} "
          f"mem_official_over_ours={fmt(ratio(m_off, m_ours), 3)}")


def main(argv=None):
    args = parse_args(argv)
    if args.child:
        return child_main(args)
    import torch
    if args.device is None:
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    threads = pin_threads(args.threads)
    notes = [f"threads pinned to {threads} in every process (OMP_NUM_THREADS and torch.set_num_threads)"]
    if args.steps < 5:
        notes.append(f"note: {args.steps} timed steps per process; take 5 or more for figures to quote")
    if args.batch_size < 2 and args.official_src:
        notes.append("note: the official model fails at batch size 1 (its squeeze() drops the batch dimension)")
    kinds = list(KINDS)
    if not args.official_src:
        kinds.remove("official")
        notes.append(f"no --official_src: only ours vs the encoder. For the official code: git clone {OFFICIAL_URL} "
                     "and pass --official_src with the clone's folder (its CUDA ops need not be built)")
    elif not (Path(args.official_src) / "pcdet").is_dir():
        sys.exit(f"--official_src {args.official_src}: no pcdet/ folder; expected a checkout of {OFFICIAL_URL}")
    from scan_frames import frames_dir
    folder = frames_dir(args.points, 2 * args.batch_size)
    busy = [w for w in [load_warning()] if w]
    results = {kind: [] for kind in KINDS}
    failed = False
    for _ in range(args.rounds):
        for kind in list(kinds):
            warning = load_warning()
            if warning and not busy:
                busy.append(warning)
            result, error = launch(kind, args, folder)
            if error:
                print(error, file=sys.stderr)
                failed = True
                if kind != "official":
                    sys.exit(1)
                notes.append("the official run failed; its error is printed above")
                kinds.remove("official")
            else:
                results[kind].append(result)
    off = results["official"]
    if off:
        notes.append("official: stubbed modules: " + (", ".join(off[0]["stubbed"]) or "none"))
        notes.append("official: runtime shims: " + ("; ".join(off[0]["shims"]) or "none"))
        if off[0]["geometry_changed"]:
            notes.append("official: config set to ours: " + "; ".join(off[0]["geometry_changed"]))
    warning = load_warning()
    if warning and not busy:
        busy.append(warning)
    notes.extend(busy)
    report(args, results, folder, notes)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
