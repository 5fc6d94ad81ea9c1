"""benchmarks/gpu_checks.py, the heart of benchmarks/gpu.sh, rehearsed on the CPU so that the prepared GPU run
works on the day a device is lent (its checks pass here on small frames; no timing is asserted)."""
import os
import subprocess
import sys
from pathlib import Path

from pcdet_bevmae.demo import write_folder

REPO = Path(__file__).resolve().parents[1]


def test_gpu_checks_pass_on_cpu(tmp_path):
    write_folder(tmp_path, num_frames=1, seed=5, fmt="npy", num_beams=16, azimuth_steps=512, progress=False)
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_checks.py"), "--device", "cpu",
                           "--cfg_file", str(REPO / "cfgs" / "demo" / "bevmae_demo.yaml"), "--points", str(tmp_path),
                           "--batch_size", "1", "--amp_steps", "2"],
                          capture_output=True, text=True, timeout=600, cwd=REPO,
                          env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore"))
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    for check in ("amp_loss", "amp_steps", "step_time", "sparse_vs_dense"):
        assert f"| {check} | ok |" in out
    assert proc.stdout.strip().endswith("gpu_checks=ok")
