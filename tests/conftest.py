import os

import pytest

# Matplotlib must never try to open a window in tests.
os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    for item in items:
        slow = item.get_closest_marker("slow")
        if slow is not None:
            reason = slow.kwargs.get("reason", "a lighter case covers the same code and claim; use --runslow")
            item.add_marker(pytest.mark.skip(reason=f"slow: {reason}"))


@pytest.fixture(scope="session")
def two_hemisphere_file(tmp_path_factory):
    """A small cortexflow file on fsaverage5's two pial hemispheres: 6 frames at 250 Hz of a map in volts,
    written by the Writer (no flow run); returns (path, vertices, faces, part_of, times, data (T, V))."""
    import numpy as np
    from nilearn import datasets

    from cortexflow.io import Writer

    pial = datasets.load_fsaverage("fsaverage5")["pial"]
    vs = [np.asarray(pial.parts[h].coordinates, dtype=float) for h in ("left", "right")]
    fs = [np.asarray(pial.parts[h].faces, dtype=np.int64) for h in ("left", "right")]
    vertices, faces = np.vstack(vs), np.vstack([fs[0], fs[1] + len(vs[0])])
    part_of = np.repeat([0, 1], [len(vs[0]), len(vs[1])])
    times = 0.1 + np.arange(6) / 250.0
    data = 1e-6 * np.sin(vertices[:, 1] / 20.0)[None, :] * np.cos(np.arange(6)[:, None] + vertices[None, :, 0] / 30.0)
    path = tmp_path_factory.mktemp("two_hemispheres") / "eeg.h5"
    with Writer(path, key="test", config={"mesh": {"path": "fsaverage5:pial"}}) as w:
        w.write_surface(vertices, faces, unit="mm", parts=(["left", "right"], part_of))
        w.write_times(times)
        w.write_sensors(["Cz", "Oz"], [[0.0, 0.0, 0.1], [0.0, -0.1, 0.0]])
        w.create_map("regularized", 6, len(vertices), 1, unit="V", step="regularize",
                     parameters={"flow": "heat", "time": 4.0})
        w.write_frames("regularized", 0, data[:, :, None])
        w.mark_ready()
        w.finish()
    return path, vertices, faces, part_of, times, data
