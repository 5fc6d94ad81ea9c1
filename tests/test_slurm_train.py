"""tools/scripts/slurm_train.sh against stand-ins for srun and scontrol on PATH: it asks slurm for SIGUSR1 before
the time limit, passes train.py's exit code on, and on 75 ("restart me", docs/preemption.md) submits the job again
from a login node or requeues the batch job it runs in."""
import os
import stat
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

def fake_slurm(tmp_path, codes):
    """srun and scontrol stand-ins on PATH: srun logs its arguments and exits with the next of `codes`."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (tmp_path / "codes").write_text("\n".join(str(c) for c in codes) + "\n")
    scripts = {
        "srun": f'echo "srun $*" >> {tmp_path}/calls\ncode=$(head -n1 {tmp_path}/codes)\n'
                f'sed -i 1d {tmp_path}/codes\nexit "$code"\n',
        "scontrol": f'echo "scontrol $*" >> {tmp_path}/calls\n',
    }
    for name, body in scripts.items():
        path = bin_dir / name
        path.write_text("#!/usr/bin/env bash\n" + body)
        path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return bin_dir


@pytest.mark.parametrize("job_id, codes, want_exit, want_calls", [
    (None, [75, 75, 0], 0, ["srun"] * 3),                # from a login node: submitted again until it finishes
    (None, [1], 1, ["srun"]),                            # a failure is passed on, not retried
    ("4242", [75], 0, ["srun", "scontrol requeue 4242"]),  # inside a batch job: requeued
    (None, [75, 75, 75], 75, ["srun"] * 3),              # MAX_REQUEUES=2 restarts at most
])
def test_slurm_train_requests_the_warning_signal_and_restarts_on_75(tmp_path, job_id, codes, want_exit, want_calls):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(PATH=f"{fake_slurm(tmp_path, codes)}:{env['PATH']}", MAX_REQUEUES="2", PORT="23456")
    if job_id:
        env["SLURM_JOB_ID"] = job_id
    proc = subprocess.run([str(REPO / "tools" / "scripts" / "slurm_train.sh"), "part", "job", "16", "--cfg_file",
                           "x.yaml"], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == want_exit, proc.stderr
    calls = (tmp_path / "calls").read_text().splitlines()
    assert [c if c.startswith("scontrol") else c.split()[0] for c in calls] == want_calls
    for call in calls:
        if call.startswith("srun"):
            assert "--signal=USR1@120" in call and "--kill-on-bad-exit=1" in call and "--ntasks=16" in call
            assert call.endswith("--launcher slurm --tcp_port 23456 --cfg_file x.yaml")
