"""The tests' process helpers: a launcher's group dies with it, and leftovers are found by their folder."""
import os
import subprocess
import sys
import time

from processes import leftovers, run_group


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_child_the_launcher_left_behind_dies_with_the_group():
    script = ("import subprocess, sys; child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(300)'], "
              "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); print(child.pid)")
    proc = run_group([sys.executable, "-c", script], dict(os.environ), timeout=60)
    assert proc.returncode == 0
    orphan = int(proc.stdout)
    deadline = time.time() + 10
    while _alive(orphan) and time.time() < deadline:
        time.sleep(0.05)
    assert not _alive(orphan)


def test_leftovers_name_the_process_by_its_folder(tmp_path):
    marker = str(tmp_path / "found")
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)", marker])
    try:
        deadline = time.time() + 10
        while not (found := leftovers(marker)) and time.time() < deadline:   # until its exec shows in /proc
            time.sleep(0.02)
        assert [pid for pid, _ in found] == [child.pid] and marker in found[0][1]
    finally:
        child.kill()
        child.wait()
