"""Serial, process-pool and Dask backends give identical results, streaming with bounded memory."""
import numpy as np
import pytest

from cortexflow.pipeline import run_frames


class RingSmoother:
    """A stand-in per-frame function (tests only): Jacobi smoothing on a ring, floating-point heavy."""

    def __init__(self, iterations=50):
        self.iterations = iterations

    def __call__(self, frame):
        u = np.array(frame, dtype=float)
        for _ in range(self.iterations):
            u = 0.5 * u + 0.25 * (np.roll(u, 1, axis=0) + np.roll(u, -1, axis=0)) + 1e-3 * np.sin(u)
        return u, {"energy_final": float(np.sum(np.diff(u, axis=0) ** 2)), "seconds": 0.0}


def _frames(n=12, V=300, m=2):
    rng = np.random.default_rng(42)
    data = rng.normal(size=(n, V, m))
    return lambda i: data[i]


def _collect(backend, **kw):
    out = {}
    run_frames(RingSmoother(), _frames(), range(12), lambda i, v, d: out.__setitem__(i, (v, d)),
               backend=backend, workers=2, quiet=True, **kw)
    assert sorted(out) == list(range(12))
    return out


@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=":0")
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


def test_backends_are_identical(dask_client):
    serial = _collect("serial")
    for other in (_collect("processes"), _collect("dask", scheduler=dask_client)):
        for i in range(12):
            assert np.array_equal(serial[i][0], other[i][0])  # bit for bit
            assert serial[i][1] == other[i][1]


def test_dask_own_local_cluster():
    pytest.importorskip("distributed")
    serial = _collect("serial")
    own = _collect("dask")  # starts and stops its own LocalCluster of worker processes
    assert all(np.array_equal(serial[i][0], own[i][0]) for i in range(12))


@pytest.mark.parametrize("backend", ["processes", "dask"])
def test_frames_stream_within_window(backend, dask_client):
    """At most `window` frames are read ahead of the results: memory stays bounded."""
    frames = _frames(n=30)
    state = {"read": 0, "done": 0, "ahead": 0}

    def get(i):
        state["read"] += 1
        state["ahead"] = max(state["ahead"], state["read"] - state["done"])
        return frames(i % 12)

    def done(i, v, d):
        state["done"] += 1

    run_frames(RingSmoother(5), get, range(30), done, backend=backend, workers=2, window=3, quiet=True,
               scheduler=dask_client if backend == "dask" else None)
    assert state["done"] == 30 and state["ahead"] <= 3


def test_only_todo_frames_run():
    seen = []
    run_frames(RingSmoother(1), _frames(), [3, 7], lambda i, v, d: seen.append(i), quiet=True)
    assert seen == [3, 7]


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        run_frames(RingSmoother(), _frames(), [0], lambda *a: None, backend="mpi")


@pytest.mark.parametrize("tolerance", [None, 1e-3], ids=["fixed-steps", "tolerance"])
def test_real_regularizer_identical_across_backends(dask_client, tolerance):
    """The shipped per-frame step (mesh -> band -> Beltrami -> vertices) on the three backends; with a
    tolerance the adaptive steps are the same everywhere too."""
    from cortexflow.mesh import Mesh
    from cortexflow.pipeline import Regularizer, build_levelset
    from data_synth.surfaces import icosphere, real_spherical_harmonic

    v, f = icosphere(2)
    levelset = build_levelset(Mesh(v, f, "m", "sphere"), spacing=0.2)
    reg = Regularizer(levelset, "beltrami", time=0.02, beta=2.0, tolerance=tolerance)
    data = np.stack([real_spherical_harmonic(l, 0, v) for l in (1, 2, 3)])[:, :, None]
    results = {}
    for backend in ("serial", "processes", "dask"):
        out = {}
        run_frames(reg, lambda i: data[i], range(3), lambda i, val, d: out.__setitem__(i, val), backend=backend,
                   workers=2, quiet=True, scheduler=dask_client if backend == "dask" else None)
        results[backend] = np.stack([out[i] for i in range(3)])
    assert not np.allclose(results["serial"], data)  # the flow did something
    assert np.array_equal(results["serial"], results["processes"])
    assert np.array_equal(results["serial"], results["dask"])


def test_dask_scheduler_address(dask_client):
    serial = _collect("serial")
    remote = _collect("dask", scheduler=dask_client.scheduler.address)  # what --scheduler ADDRESS passes
    assert all(np.array_equal(serial[i][0], remote[i][0]) for i in range(12))
