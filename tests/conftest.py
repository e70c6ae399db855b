import os

import common  # noqa: F401  (torch's OpenMP threads wait passively: common/threads.py; before any test imports torch)

# highway-env renders frames through pygame; "dummy" would make them all zeros.
os.environ.pop("SDL_VIDEODRIVER", None)
import pytest


@pytest.fixture
def small_disk(tmp_path):
    """A real file system of 1 MiB (a tmpfs mounted for the test), to fill up; skipped where mounting is not allowed."""
    import subprocess

    mount = tmp_path / "small-disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,mode=0755", "tmpfs", str(mount)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'mount failed'}); the fault-injection tests cover ENOSPC")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
