"""Child processes of the tests: a launcher's whole process group ends with the test that started it.

torchrun's ranks, and DataLoader workers under them, can outlive a launcher that is killed or times out; a test
that only waits for the launcher leaves them sleeping. `run_group` kills the group whatever happens;
`leftovers` finds processes that still name a folder of this test session (the session fixture in conftest
kills them and warns with their command lines, which name the test's tmp folder)."""
import os
import signal
import subprocess
import time
from pathlib import Path


def run_group(cmd, env, timeout):
    """subprocess.run(cmd, capture_output=True, text=True) in a new session, killed as a group at the end."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        kill_group(proc.pid)
        proc.communicate()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def kill_group(pgid):
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def kill_at_first_checkpoint(cmd, out, env, timeout=300):
    """Start a training command and kill -9 its whole group (DataLoader workers too, which a kill of the launcher
    alone can leave sleeping) as soon as `out`/ckpt/checkpoint_epoch_1.pth exists."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    first = Path(out) / "ckpt" / "checkpoint_epoch_1.pth"
    deadline = time.time() + timeout
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    kill_group(proc.pid)
    proc.wait()
    assert first.exists(), "no checkpoint of epoch 1 before the deadline"
    assert proc.returncode == -signal.SIGKILL


def leftovers(marker):
    """(pid, command line) of every process but this one whose command line contains `marker`."""
    found = []
    for entry in Path("/proc").glob("[0-9]*"):
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        line = " ".join(a.decode(errors="replace") for a in args if a)
        if marker in line and int(entry.name) != os.getpid():
            found.append((int(entry.name), line))
    return found
