"""benchmarks/gpu_checks.py, the heart of benchmarks/gpu.sh, rehearsed on the CPU so that the prepared GPU run
works on the day a device is lent (its checks pass here on small frames; no timing is asserted)."""
from pathlib import Path

from conftest import run_python
from pcdet_bevmae.demo import write_folder

REPO = Path(__file__).resolve().parents[1]


def test_gpu_checks_pass_on_cpu(tmp_path):
    write_folder(tmp_path, num_frames=1, seed=5, fmt="npy", num_beams=16, azimuth_steps=512, progress=False)
    proc = run_python(REPO / "benchmarks" / "gpu_checks.py", ["--device", "cpu", "--cfg_file",
                                                              REPO / "cfgs" / "demo" / "bevmae_demo.yaml", "--points",
                                                              tmp_path, "--batch_size", "1", "--amp_steps", "2"],
                      cwd=REPO)
    out = proc.output
    assert proc.returncode == 0, out[-3000:]
    for check in ("amp_loss", "amp_steps", "step_time", "sparse_vs_dense"):
        assert f"| {check} | ok |" in out
    assert proc.stdout.strip().endswith("gpu_checks=ok")
