"""Evaluating a fine-tuned detector: OpenPCDet's own tools/test.py, run as OpenPCDet runs it (from its tools/ folder).

    python tools/evaluate.py --cfg_file ../OpenPCDet/tools/cfgs/waymo_models/centerpoint.yaml --ckpt CKPT [test.py flags]

Every flag is test.py's. Two things differ from calling it directly: `--cfg_file`, `--ckpt` and `--ckpt_dir` may
be given relative to the working directory, and torch's weights-only loader accepts the numpy scalars that
OpenPCDet's checkpoints hold in `optimizer_state` (torch >= 2.6 loads weights-only by default, and test.py then
cannot read the checkpoint OpenPCDet's training wrote). The detector is stock: nothing of the plugin is needed.
"""
import os
import sys
from pathlib import Path

from ..version import version_requested, version_text
from .train import (HandOffError, _opc_cfg_path, _split, batch_flag_value, openpcdet_tools_dir,
                              run_openpcdet_script)

_PATHS = ("--cfg_file", "--ckpt", "--ckpt_dir")
USAGE = """usage: tools/evaluate.py --cfg_file DETECTOR_CFG --ckpt CKPT [OpenPCDet test.py flags ...]
       tools/evaluate.py --version

Evaluate a fine-tuned detector with OpenPCDet's own tools/test.py, run from its tools/ folder. Every flag is
test.py's (--batch_size, the total over all GPUs of all nodes; --launcher pytorch; --ckpt_dir; --eval_all; --set
...); with OpenPCDet installed, --help also prints test.py's own list. Two things differ from running test.py
directly: --cfg_file, --ckpt and --ckpt_dir may be relative to the working directory, and OpenPCDet's checkpoints
load under torch >= 2.6 (its weights-only torch.load refuses their numpy scalars otherwise). Needs OpenPCDet
importable in this Python (docs/install.md)."""


def pcdet_missing_message(python=None):
    """The error without `pcdet`: what to install, into which Python."""
    return (f"tools/evaluate.py runs OpenPCDet's tools/test.py, which imports pcdet, and `import pcdet` fails in "
            f"{python or sys.executable}. Install OpenPCDet into this environment from its source tree: with it "
            "activated, `git clone https://github.com/open-mmlab/OpenPCDet ../OpenPCDet && cd ../OpenPCDet && pip "
            "install -r requirements.txt && python setup.py develop` (docs/install.md, OpenPCDet)")


def openpcdet_test_argv(argv, tools_dir, env=None, gpus_per_node=None, notes=None):
    """argv for OpenPCDet's test.py run from `tools_dir`: --cfg_file relative to it when the config lies there (so
    OpenPCDet's output/<group>/<cfg> naming holds), else absolute; --ckpt and --ckpt_dir absolute; --batch_size,
    the total over all ranks, given as test.py counts it (as for training: `openpcdet_batch_size`), with a note
    appended to `notes` when it changes."""
    argv, out, i = list(argv), [], 0
    launcher = dict(_split(argv)[0]).get("--launcher") or "none"
    while i < len(argv):
        token = argv[i]
        if token == "--set":
            return out + argv[i:]
        flag, value = token.split("=", 1) if token.startswith("--") and "=" in token else (token, None)
        if flag in _PATHS + ("--batch_size",):
            if value is None and i + 1 < len(argv):
                value, i = argv[i + 1], i + 1
            if value is not None and flag == "--batch_size":
                value, note = batch_flag_value(value, launcher, os.environ if env is None else env, gpus_per_node)
                if note and notes is not None:
                    notes.append(note)
            elif value is not None:
                value = (_opc_cfg_path(value, tools_dir) if flag == "--cfg_file"
                         else str(Path(value).expanduser().resolve()))
        elif flag == "--local-rank":
            flag = "--local_rank"
        out += [flag] if value is None else [flag, value]
        i += 1
    return out


def main(argv=None):
    from ..checkpoints.files import numpy_scalars_allowed
    from . import bridge as openpcdet

    argv = list(sys.argv[1:] if argv is None else argv)
    if version_requested(argv):
        print(version_text())
        return 0
    asks_help = any(flag in ("-h", "--help") for flag in argv)
    if asks_help:
        print(USAGE)
    if not openpcdet.pcdet_importable():
        if asks_help:
            print("\n(OpenPCDet's test.py flags are listed here once pcdet imports: " + pcdet_missing_message() + ")")
            return 0
        raise SystemExit(pcdet_missing_message())
    if asks_help:
        print("\nOpenPCDet's tools/test.py:")
    if not openpcdet.available():
        raise SystemExit(f"OpenPCDet is installed but not usable: {openpcdet.unavailable_reason()}")
    notes = []
    try:
        tools_dir = openpcdet_tools_dir()
        test_argv = openpcdet_test_argv(argv, tools_dir, notes=notes)
    except HandOffError as err:
        raise SystemExit(str(err))
    for note in notes:
        print(f"pcdet_bevmae: note: {note}")
    with numpy_scalars_allowed():
        run_openpcdet_script(tools_dir, test_argv, "test.py")
    return 0
