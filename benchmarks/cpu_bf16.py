"""What emulated bf16 costs on a CPU without fast bf16: `tools/train.py` in fp32 and with `--use_amp` and
OPTIMIZATION.AMP_DTYPE bfloat16 (bf16 asked for by name, so it runs even where `--use_amp` alone would train in
fp32), per decoder (DECODER.SPARSE False: the dense 3x3 conv; True: the sparse one).

    python benchmarks/cpu_bf16.py [--frames 2] [--threads 1] [--repeats 1]

Each run pre-trains the demo config for one epoch of FRAMES generated demo frames at batch size 1 (FRAMES
iterations) in a fresh process; the time is the training loop's (from the log's first line to its last), so
Python's start-up and the data generation are left out. Prints one line per run and, last, per decoder the ratio
bf16 / fp32 of the median times, with min-max of each. Whether this CPU has fast bf16: `python -c "import torch;
print(torch.backends.cpu.get_cpu_capability(), torch.ops.mkldnn._is_mkldnn_bf16_supported())"`.
"""
import argparse
import datetime
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_common import load_warning, spread, thread_env

REPO = Path(__file__).resolve().parents[1]
STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})")


def log_seconds(log_text):
    """Seconds between the first and the last time-stamped line of a training log."""
    stamps = [m.group(1) for m in map(STAMP.match, log_text.splitlines()) if m]
    first, last = (datetime.datetime.strptime(s, "%Y-%m-%d %H:%M:%S,%f") for s in (stamps[0], stamps[-1]))
    return (last - first).total_seconds()


def train_seconds(data, out, sparse, bf16, threads):
    cmd = [sys.executable, str(REPO / "tools" / "train.py"), "--cfg_file", str(REPO / "cfgs/demo/bevmae_demo.yaml"),
           "--output_dir", str(out), "--epochs", "1", "--batch_size", "1", "--workers", "0", "--no_progress"]
    cmd += ["--use_amp"] if bf16 else []
    cmd += ["--set", "DATA_CONFIG.DATA_PATH", str(data), "MODEL.DECODER.SPARSE", str(sparse)]
    cmd += ["OPTIMIZATION.AMP_DTYPE", "bfloat16"] if bf16 else []
    proc = subprocess.run(cmd, capture_output=True, text=True, env=thread_env(threads), cwd=REPO)
    if proc.returncode:
        raise SystemExit(proc.stdout[-2000:] + proc.stderr[-2000:])
    return log_seconds(max(Path(out).glob("train_*.log")).read_text())


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    warning = load_warning()
    if warning:
        print(warning)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "frames"
        subprocess.run([sys.executable, str(REPO / "tools" / "make_demo_data.py"), "--out", str(data), "--num_frames",
                        str(args.frames), "--quiet"], check=True, env=thread_env(args.threads))
        times = {}
        for sparse in (False, True):
            for bf16 in (False, True):
                for i in range(args.repeats):
                    out = Path(tmp) / f"run_{sparse}_{bf16}_{i}"
                    seconds = train_seconds(data, out, sparse, bf16, args.threads)
                    times.setdefault((sparse, bf16), []).append(seconds)
                    print(f"DECODER.SPARSE {sparse!s:5} {'bf16' if bf16 else 'fp32'}: {seconds:7.1f} s "
                          f"({args.frames} iterations)", flush=True)
    for sparse in (False, True):
        (fp32, fp32_min, fp32_max), (bf16, bf16_min, bf16_max) = (spread(times[(sparse, b)]) for b in (False, True))
        print(f"DECODER.SPARSE {sparse}: bf16 / fp32 = {bf16 / fp32:.1f}x (median {bf16:.1f} s, {bf16_min:.1f}-"
              f"{bf16_max:.1f} / median {fp32:.1f} s, {fp32_min:.1f}-{fp32_max:.1f})")


if __name__ == "__main__":
    main()
