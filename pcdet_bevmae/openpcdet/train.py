"""Training a detector config with OpenPCDet's own tools/train.py: a detector config given to tools/finetune.py
(or to tools/train.py) goes there.

The plugin is registered first, and the pre-trained weights (`--pretrained_model` or `MODEL.PRETRAINED_MODEL` in
the detector config) load through `transfer.load_pretrained`: a `loaded/total` report per module, and a
loud failure when an encoder weight would keep its initial value, unless `MODEL.PRETRAINED_STRICT: False`.

OpenPCDet's train.py runs as OpenPCDet runs it: from its tools/ folder (found next to the `pcdet` package, or
at $OPENPCDET_ROOT/tools), so `_BASE_CONFIG_: cfgs/dataset_configs/...` in detector configs resolves there and
the output goes to OpenPCDet/output/<group>/<tag>/<extra_tag>. Paths on our command line are made absolute
first. Flags only our pre-training has (--output_dir, --seed, --no_progress, --dist_timeout, the preemption
flags) are dropped with a note; `--local-rank` becomes `--local_rank`. `--batch_size` means what it means in pre-training, the total over
all ranks of all nodes: OpenPCDet's train.py divides its own by the GPUs of one node under `--launcher pytorch`,
so the hand-off passes it the value that gives the same frames per rank (`openpcdet_batch_size`). During the run
torch's weights-only unpickler accepts numpy scalars, which OpenPCDet's own checkpoints contain (torch>=2.6
otherwise refuses them in its resume and evaluation).
"""
import argparse
import os
import runpy
import sys
from pathlib import Path

from ..backends import spconv_cpu
from ..config import ConfigError
from ..defaults import MASKING_STEPS
from ..schema import resolve
from ..version import add_version_flag

# Our flags that take a value, and those OpenPCDet's train.py lacks.
_VALUE_FLAGS = {"--cfg_file", "--batch_size", "--epochs", "--workers", "--extra_tag", "--ckpt", "--pretrained_model",
                "--launcher", "--tcp_port", "--seed", "--local_rank", "--local-rank", "--max_ckpt_save_num",
                "--output_dir", "--dist_timeout", "--ckpt_save_iters", "--ckpt_save_minutes", "--stop_signals"}
_EPOCH_ENDS_ONLY = "OpenPCDet's train.py writes checkpoints at epoch ends only (docs/preemption.md)"
_DROPPED = {"--output_dir": "OpenPCDet writes to OpenPCDet/output/<group>/<cfg>/<extra_tag>",
            "--seed": "OpenPCDet seeds with --fix_random_seed (666 + rank)",
            "--no_progress": "OpenPCDet's train.py has no such flag",
            "--dist_timeout": "OpenPCDet's train.py has no such flag; its process group keeps torch's default "
                              "timeout",
            "--ckpt_save_iters": _EPOCH_ENDS_ONLY,
            "--ckpt_save_minutes": _EPOCH_ENDS_ONLY,
            "--stop_signals": "OpenPCDet's train.py handles no stop signal (docs/preemption.md)"}
_PATH_FLAGS = ("--ckpt", "--pretrained_model")


class HandOffError(RuntimeError):
    pass


def openpcdet_tools_dir():
    """OpenPCDet's tools/ folder (holding train.py): $OPENPCDET_ROOT/tools, else next to the pcdet package."""
    from .bridge import pcdet_package_dir

    candidates = []
    if os.environ.get("OPENPCDET_ROOT"):
        candidates.append(Path(os.environ["OPENPCDET_ROOT"]).expanduser() / "tools")
    package = pcdet_package_dir()
    if package is not None:
        candidates.append(package.parent / "tools")
    for candidate in candidates:
        if (candidate / "train.py").is_file():
            return candidate.resolve()
    looked = ", ".join(map(str, candidates)) or "nowhere: pcdet does not import and OPENPCDET_ROOT is not set"
    raise HandOffError(
        f"OpenPCDet's tools/train.py not found (looked in {looked}): fine-tuning runs "
        "OpenPCDet's own training script; install OpenPCDet from its source tree (`python setup.py develop`) or "
        "set OPENPCDET_ROOT to the checkout")


def _split(argv):
    """[(flag, value or None)] for the flags before --set, and the --set remainder (with --set itself)."""
    items, rest, i = [], [], 0
    argv = list(argv)
    while i < len(argv):
        token = argv[i]
        if token == "--set":
            rest = argv[i:]
            break
        if token.startswith("--") and "=" in token:
            flag, value = token.split("=", 1)
            items.append((flag, value))
        elif token in _VALUE_FLAGS and i + 1 < len(argv):
            items.append((token, argv[i + 1]))
            i += 1
        else:
            items.append((token, None))
        i += 1
    return items, rest


def _opc_cfg_path(cfg_file, tools_dir):
    """The config path for OpenPCDet's train.py: relative to tools/ when it lies there (so OpenPCDet's
    output/<group>/<tag> naming works as usual), else absolute."""
    path = Path(cfg_file).resolve()
    try:
        return path.relative_to(tools_dir).as_posix()
    except ValueError:
        return str(path)


def _resolve_file(value, what, tools_dir):
    path = Path(value).expanduser()
    for candidate in ([path] if path.is_absolute() else [Path.cwd() / path, tools_dir / path]):
        if candidate.is_file():
            return str(candidate.resolve())
    raise HandOffError(f"{what} {value}: no such file (relative paths are tried from the working directory, "
                       f"then from {tools_dir})")


def pretrained_strict(model_cfg):
    try:
        return resolve("detector", model_cfg).PRETRAINED_STRICT
    except ConfigError as err:
        raise HandOffError(str(err)) from None


def openpcdet_batch_size(total, launcher, world_size, gpus_per_node):
    """(the --batch_size to give OpenPCDet's train.py, frames per rank) for `total` frames per optimizer step over
    all ranks of all nodes, as `--batch_size` counts in this project's pre-training (each rank: total / world size).

    OpenPCDet's train.py divides its --batch_size by what its init_dist_<launcher> returns: the world size under
    slurm, 1 without a launcher, but under pytorch (torchrun) torch.cuda.device_count(), the GPUs of one node. So
    under pytorch it must be given frames per rank x GPUs per node (2 nodes x 8 GPUs, total 64: 32)."""
    if launcher == "none":
        return total, total
    if world_size < 1 or total % world_size:
        raise HandOffError(f"--batch_size {total} is the total over all {world_size} ranks and must be divisible "
                           f"by it; use a multiple of {world_size}")
    per_rank = total // world_size
    if launcher == "slurm":
        return total, per_rank
    if launcher == "pytorch":
        if gpus_per_node < 1:
            raise HandOffError("--launcher pytorch: OpenPCDet's train.py divides --batch_size by "
                               "torch.cuda.device_count(), which is 0 here; it trains on CUDA GPUs only")
        return per_rank * gpus_per_node, per_rank
    raise HandOffError(f"--launcher {launcher!r}: use none, pytorch or slurm")


def launch_world_size(launcher, env):
    """The number of ranks of a `launcher` run, from the environment its launcher sets (torchrun: WORLD_SIZE;
    srun: SLURM_NTASKS); 1 without a launcher."""
    if launcher == "none":
        return 1
    key, starter = {"pytorch": ("WORLD_SIZE", "torchrun (tools/scripts/dist_train.sh)"),
                    "slurm": ("SLURM_NTASKS", "srun (tools/scripts/slurm_train.sh)")}.get(launcher, (None, None))
    if key is None:
        raise HandOffError(f"--launcher {launcher!r}: use none, pytorch or slurm")
    try:
        return int(env[key])
    except (KeyError, ValueError):
        raise HandOffError(f"--launcher {launcher}: {key} is {env.get(key, 'not set')!r}; start the run with "
                           f"{starter}") from None


def batch_flag_value(value, launcher, env, gpus_per_node):
    """(--batch_size value for OpenPCDet's train.py, a note or None)."""
    try:
        total = int(value)
    except ValueError:
        raise HandOffError(f"--batch_size {value!r}: a whole number (the total over all ranks)") from None
    world_size = launch_world_size(launcher, env)
    if launcher == "pytorch" and gpus_per_node is None:
        import torch

        gpus_per_node = torch.cuda.device_count()
    passed, per_rank = openpcdet_batch_size(total, launcher, world_size, gpus_per_node or 0)
    if passed == total:
        return str(total), None
    return str(passed), (f"--batch_size {total} is the total over {world_size} ranks ({per_rank} per rank); "
                         f"OpenPCDet's train.py and test.py divide their --batch_size by the {gpus_per_node} GPUs "
                         f"of one node under --launcher pytorch, so they are given --batch_size {passed} (their "
                         f"log's total_batch_size counts one node: {passed})")


def openpcdet_argv(argv, cfg, cfg_file, tools_dir, env=None, gpus_per_node=None):
    """(argv for OpenPCDet's train.py, pretrained checkpoint or None, notes for the user). `env` (default:
    os.environ) and `gpus_per_node` (default: torch.cuda.device_count()) give the launch that --batch_size is
    translated for."""
    items, rest = _split(argv)
    launcher = dict(items).get("--launcher") or "none"
    out, notes, pretrained = [], [], None
    for flag, value in items:
        if flag in _DROPPED:
            notes.append(f"{flag} is not passed on: {_DROPPED[flag]}")
            continue
        if flag == "--cfg_file":
            value = _opc_cfg_path(cfg_file, tools_dir)
        elif flag == "--batch_size" and value is not None:
            value, note = batch_flag_value(value, launcher, os.environ if env is None else env, gpus_per_node)
            notes += [note] if note else []
        elif flag == "--local-rank":
            flag = "--local_rank"
        elif flag in _PATH_FLAGS:
            value = _resolve_file(value, flag, tools_dir)
            if flag == "--pretrained_model":
                pretrained = value
        out += [flag] if value is None else [flag, value]
    if "--cfg_file" not in out:
        out = ["--cfg_file", _opc_cfg_path(cfg_file, tools_dir)] + out
    from_cfg = cfg.MODEL.get("PRETRAINED_MODEL", None)
    if pretrained is None and from_cfg:
        pretrained = _resolve_file(from_cfg, "MODEL.PRETRAINED_MODEL", tools_dir)
        out += ["--pretrained_model", pretrained]
    elif pretrained is not None and from_cfg:
        notes.append(f"--pretrained_model {pretrained} is used instead of MODEL.PRETRAINED_MODEL {from_cfg}")
    return out + rest, pretrained, notes


def run_openpcdet_script(tools_dir, argv, script="train.py"):
    """Run OpenPCDet's tools/<script> as `python <script> argv` from tools/, in this process (an entry point: the
    spconv CPU patches apply first, as OpenPCDet's own modules run there)."""
    spconv_cpu.apply()
    tools_dir = Path(tools_dir)
    saved = os.getcwd(), list(sys.argv), list(sys.path)
    os.chdir(tools_dir)
    sys.path.insert(0, str(tools_dir))
    sys.argv = [str(tools_dir / script)] + list(argv)
    try:
        runpy.run_path(str(tools_dir / script), run_name="__main__")
    finally:
        os.chdir(saved[0])
        sys.argv[:] = saved[1]
        sys.path[:] = saved[2]


def hand_off(cfg, cfg_file, argv=None, tools_dir=None, script="train.py", out=print):
    """Train the detector config `cfg_file` with OpenPCDet's training script, plugin registered and the
    pre-trained weights loading through the reporting loader. Returns 0 when training finished."""
    from ..checkpoints.files import numpy_scalars_allowed
    from . import bridge as openpcdet

    if not openpcdet.available():
        raise HandOffError(f"OpenPCDet is installed but not usable: {openpcdet.unavailable_reason()}")
    argv = list(sys.argv[1:] if argv is None else argv)
    tools_dir = Path(tools_dir).resolve() if tools_dir is not None else openpcdet_tools_dir()
    strict = pretrained_strict(cfg.MODEL)
    opc_argv, pretrained, notes = openpcdet_argv(argv, cfg, cfg_file, tools_dir)
    out(f"pcdet_bevmae: {cfg.MODEL.NAME} is a detector config; handing it to OpenPCDet's {tools_dir / script}")
    for note in notes:
        out(f"pcdet_bevmae: note: {note}")
    if pretrained is not None:
        out(f"pcdet_bevmae: pre-trained weights {pretrained} load through the reporting loader "
            f"(PRETRAINED_STRICT: {strict})")
    restore = openpcdet.use_reporting_loader(pretrained, strict) if pretrained is not None else None
    try:
        # OpenPCDet's own checkpoints hold numpy scalars, which torch>=2.6's default weights-only torch.load
        # refuses: its resume would silently start over and its evaluation after training would fail.
        with numpy_scalars_allowed():
            run_openpcdet_script(tools_dir, opc_argv, script)
    finally:
        if restore is not None:
            restore()
    return 0


def hand_detector_config_to_openpcdet(cfg, cfg_file, argv):
    """Train the detector config with OpenPCDet's own tools/train.py (see `hand_off`); never returns.

    Raises SystemExit naming `cfg_file`: with the exit code of the training, with the reason it could not
    start, or, without OpenPCDet, with how to install it."""
    from .bridge import pcdet_importable

    if not pcdet_importable():
        raise SystemExit(
            f"{cfg_file}: MODEL.NAME {cfg.MODEL.NAME!r} is a detector config. Fine-tuning needs OpenPCDet: install "
            "it from its source (github.com/open-mmlab/OpenPCDet: `pip install -r requirements.txt && python "
            "setup.py develop`), then run `python tools/finetune.py --cfg_file <detector config> "
            "--pretrained_model <BEV-MAE checkpoint>`.")
    from ..transfer import PretrainedLoadError

    try:
        code = hand_off(cfg, cfg_file, argv=argv)
    except (HandOffError, PretrainedLoadError) as err:
        raise SystemExit(f"{cfg_file}: {err}")
    raise SystemExit(code)


def build_parser():
    parser = argparse.ArgumentParser(
        description="Fine-tune a stock OpenPCDet detector from a BEV-MAE checkpoint: the detector config and "
                    "every other flag go to OpenPCDet's own tools/train.py (its flags: --batch_size, --epochs, "
                    "--pretrained_model, --launcher, ...), run from its tools/ folder with the plugin registered. "
                    "--batch_size is the total over all ranks of all nodes, as in pre-training. "
                    f"This project's {', '.join(_DROPPED)} are not passed on.")
    parser.add_argument("--cfg_file", type=str, required=True, help="detector config (OpenPCDet yaml)")
    parser.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER,
                        help="override config keys: --set A.B 1 C.D '[1, 2]' (must come last)")
    return add_version_flag(parser)


def main(argv=None):
    """`tools/finetune.py`: the detector config goes to OpenPCDet's tools/train.py; a pre-training config is
    refused with a pointer to tools/train.py."""
    from ..schema import load_config

    argv = list(sys.argv[1:] if argv is None else argv)
    args, _ = build_parser().parse_known_args(argv)  # the other flags are OpenPCDet's train.py's to check
    try:
        cfg = load_config(args.cfg_file, args.set_cfgs, validate=False)
    except ConfigError as err:
        raise SystemExit(f"config error in {args.cfg_file}: {err}")
    name = (cfg.get("MODEL") or {}).get("NAME")
    if not name:
        raise SystemExit(f"{args.cfg_file}: no MODEL.NAME; give an OpenPCDet detector config")
    if name in MASKING_STEPS:
        raise SystemExit(f"{args.cfg_file}: MODEL.NAME {name!r} is a pre-training config; pre-train with "
                         f"`python tools/train.py --cfg_file {args.cfg_file}`, then fine-tune a detector config "
                         "here with --pretrained_model <the checkpoint>")
    hand_detector_config_to_openpcdet(cfg, args.cfg_file, argv)
