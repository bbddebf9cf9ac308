"""A run killed with SIGKILL mid-way resumes, keeping every finished frame."""
import os
import shutil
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
from cortexflow.pipeline import ComputedMap, OutputFile, StoredMap, write_maps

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
    out = OutputFile(output, "same-configuration", {"test": True}, mesh, N_FRAMES, times=np.arange(N_FRAMES) / 10.0)
    return write_maps(out, [StoredMap("input", "", "input", {}, block=lambda a, b: data[a:b])],
                      ComputedMap("out", "", "step", {}, Slow(delay, calls), lambda i: data[i]), quiet=True)


def _snapshot(path, name="out"):
    """(done mask, data) of a partial file, read from a fresh copy: HDF5 shares one cached state between
    all opens of the same file in a process, which would go stale while another process writes it."""
    try:
        copy = path.with_name(f"snapshot-{time.monotonic_ns()}.h5")
        shutil.copyfile(path, copy)
    except FileNotFoundError:
        return None, None
    try:
        with h5py.File(copy, "r", locking=False) as f:
            return f[f"maps/{name}/done"][...].astype(bool), f[f"maps/{name}/data"][...]
    except (OSError, KeyError):  # caught mid-setup: not ready yet
        return None, None
    finally:
        copy.unlink()


def _done(path, name="out"):
    return _snapshot(path, name)[0]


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
        write_maps(OutputFile(out, "k", {}, mesh, N_FRAMES), [],
                   ComputedMap("out", "", "step", {}, Failing(), lambda i: data[i]), quiet=True)
    assert list(tmp_path.iterdir()) == []


def test_cortexflow_run_killed_and_resumed(tmp_path):
    """The real command on a real (small) pipeline: SIGKILL mid-run, then `cortexflow run` again."""
    from cortexflow.app import cli
    from cortexflow.mesh import write_mesh
    from data_synth.surfaces import icosphere, real_spherical_harmonic

    v, f = icosphere(3, radius=50.0)
    write_mesh(tmp_path / "sphere.obj", v, f)
    y = real_spherical_harmonic(2, 1, v / 50.0)
    np.save(tmp_path / "values.npy", np.stack([(1 + 0.1 * k) * y for k in range(12)]))
    toml = tmp_path / "p.toml"
    toml.write_text('[run]\noutput = "out.h5"\nreport = false\n[mesh]\npath = "sphere.obj"\n[levelset]\n'
                    'spacing = 5.0\n[values]\npath = "values.npy"\n[regularize]\nflow = "heat"\ntime = 40.0\n')
    out = tmp_path / "out.h5"
    proc = subprocess.Popen([sys.executable, "-m", "cortexflow", "run", str(toml), "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        done = _done(partial_path(out), "regularized")
        if done is not None and done.sum() >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done, data = _snapshot(partial_path(out), "regularized")
    assert 2 <= done.sum() < len(done)
    kept = data[done]
    assert cli.main(["run", str(toml), "--quiet"]) == 0
    res = read(out)
    assert res.complete and res.maps["regularized"].done.all()
    np.testing.assert_array_equal(res.maps["regularized"].data[np.flatnonzero(done)], kept)  # kept, bit for bit
    assert np.all(np.isfinite(res.maps["regularized"].data))


def test_interrupt_keeps_partial_and_cli_exit_code(tmp_path, monkeypatch):
    out = tmp_path / "out.h5"

    class Interrupted:
        def __call__(self, frame):
            if frame[0, 0] == 3:
                raise KeyboardInterrupt
            return step(frame)

    mesh = Mesh(np.zeros((V, 3)), np.array([[0, 1, 2]]), "mm", "")
    data = np.arange(N_FRAMES, dtype=float)[:, None, None] * np.ones((1, V, 1))
    with pytest.raises(KeyboardInterrupt):
        write_maps(OutputFile(out, "k", {}, mesh, N_FRAMES), [],
                   ComputedMap("out", "", "step", {}, Interrupted(), lambda i: data[i]), quiet=True)
    assert list(_done(partial_path(out))) == [True] * 3 + [False] * (N_FRAMES - 3)

    from cortexflow.app import cli
    from cortexflow.pipeline import runner

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_run", interrupted)
    toml = tmp_path / "p.toml"
    toml.write_text('[run]\noutput = "o.h5"\n[mesh]\npath = "m.obj"\n[values]\npath = "v.npy"\n'
                    '[regularize]\nflow = "heat"\ntime = 1.0\n')
    assert cli.main(["run", str(toml)]) == cli.EXIT_INTERRUPTED
