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
    kill_when_written(cmd, Path(out) / "ckpt" / "checkpoint_epoch_1.pth", env, timeout)


def kill_when_written(cmd, path, env, timeout=300):
    """Start a training command and kill -9 its whole group as soon as the file `path` exists."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    path = Path(path)
    deadline = time.time() + timeout
    while not path.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    kill_group(proc.pid)
    proc.wait()
    assert path.exists(), f"no {path.name} before the deadline"
    assert proc.returncode == -signal.SIGKILL


def act_when(cmd, env, log_path, ready, act, timeout=300):
    """Start `cmd` in a new session (stdout and stderr to `log_path`), call `act()` once `ready()` is true, wait
    for the end and kill what is left of the group. Returns (exit code, log text, seconds from act to the end)."""
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    acted = None
    try:
        deadline = time.time() + timeout
        while proc.poll() is None and time.time() < deadline:
            if acted is None and ready():
                act()
                acted = time.time()
            time.sleep(0.05)
        assert acted is not None, "the moment to act never came: " + Path(log_path).read_text()[-3000:]
        proc.wait(timeout=max(1.0, deadline - time.time()))
    finally:
        kill_group(proc.pid)
        proc.wait()
    return proc.returncode, Path(log_path).read_text(), time.time() - acted


def rank_processes(marker):
    """{rank: (pid of the rank's process, [pids of its children, e.g. DataLoader workers])} of the torchrun workers
    whose command line names `marker` (their RANK from /proc/<pid>/environ)."""
    found = {}
    pids = dict(leftovers(marker))
    parents = {}
    for pid in pids:
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
            parents[pid] = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        ranks = [e.split(b"=", 1)[1] for e in environ if e.startswith(b"RANK=")]
        if ranks:
            found.setdefault(int(ranks[0]), []).append(pid)
    out = {}
    for rank, members in found.items():
        top = [pid for pid in members if parents.get(pid) not in members]
        if len(top) == 1:
            out[rank] = (top[0], [pid for pid in members if parents.get(pid) == top[0]])
    return out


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
