"""A run killed with SIGKILL mid-way resumes, keeping every finished frame."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from cortexflow.io import partial_path, read
from cortexflow.mesh import Mesh
from cortexflow.pipeline import write_maps

N_FRAMES, V = 40, 50

# the run that gets killed: the same write_maps call as below, with a slow stand-in step
SCRIPT = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, sys.argv[2])
    from test_pipeline_resume import run
    run(sys.argv[1], delay=0.1)
""")


def step(frame):
    return 2.0 * frame + 1.0, {"seconds": 0.0, "energy": [3.0, 2.0], "energy_time": [0.0, 1.0]}


class Slow:
    def __init__(self, delay, calls=None):
        self.delay, self.calls = delay, calls

    def __call__(self, frame):
        if self.calls is not None:
            self.calls.append(int(frame[0, 0]))
        time.sleep(self.delay)
        return step(frame)


def run(output, delay=0.0, calls=None):
    mesh = Mesh(np.arange(V * 3, dtype=float).reshape(V, 3), np.array([[0, 1, 2]]), "mm", "stand-in")
    data = np.arange(N_FRAMES, dtype=float)[:, None, None] * np.ones((1, V, 1))
    return write_maps(output, key="same-configuration", config={"test": True}, mesh=mesh, n_frames=N_FRAMES,
                      frame=lambda i: data[i], func=Slow(delay, calls),
                      maps={"input": (lambda i: data[i], "", "input", {})}, result=("out", "", "step", {}),
                      times=np.arange(N_FRAMES) / 10.0, quiet=True)


def _done(path):
    try:
        with h5py.File(path, "r", locking=False) as f:
            return f["maps/out/done"][...].astype(bool)
    except (OSError, KeyError):
        return None


def test_sigkill_then_resume(tmp_path):
    out = tmp_path / "out.h5"
    here = os.path.dirname(__file__)
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(out), here])
    deadline = time.time() + 60
    while time.time() < deadline:
        done = _done(partial_path(out))
        if done is not None and done.sum() >= 5:
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the run did not get going")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists() and partial_path(out).exists()
    finished = _done(partial_path(out))
    assert 5 <= finished.sum() < N_FRAMES
    calls = []
    run(out, calls=calls)
    # only the unfinished frames were computed again, and the file is complete and correct
    assert sorted(calls) == list(np.flatnonzero(~finished))
    assert not partial_path(out).exists()
    res = read(out)
    assert res.complete and res.maps["out"].done.all()
    np.testing.assert_array_equal(res.maps["out"].data[:, 0, 0], 2.0 * np.arange(N_FRAMES) + 1.0)
    np.testing.assert_array_equal(res.maps["input"].data[:, 0, 0], np.arange(N_FRAMES))


def test_error_mid_run_leaves_nothing(tmp_path):
    out = tmp_path / "out.h5"

    class Failing:
        def __call__(self, frame):
            if frame[0, 0] == 3:
                raise RuntimeError("frame 3 failed")
            return step(frame)

    mesh = Mesh(np.zeros((V, 3)), np.array([[0, 1, 2]]), "mm", "")
    data = np.arange(N_FRAMES, dtype=float)[:, None, None] * np.ones((1, V, 1))
    with pytest.raises(RuntimeError, match="frame 3 failed"):
        write_maps(out, key="k", config={}, mesh=mesh, n_frames=N_FRAMES, frame=lambda i: data[i], func=Failing(),
                   maps={}, result=("out", "", "step", {}), quiet=True)
    assert list(tmp_path.iterdir()) == []
