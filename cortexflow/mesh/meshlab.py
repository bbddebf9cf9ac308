"""pymeshlab, called in a child process.

pymeshlab's plugin manager reads memory it has freed while the process that imported pymeshlab
exits: valgrind finds ``QThreadData::deref`` reading a block that a plugin's destructor freed, in
``PluginManager::~PluginManager`` among the exit handlers (pymeshlab 2023.12.post3 and
2025.7.post1). Depending on the state of the heap that aborts the process after its work is done
(``malloc_consolidate(): unaligned fastbin chunk detected``, exit status 134), so a finished run
would report a failure. No cortexflow process imports pymeshlab: each call runs in a fresh
interpreter, which exchanges arrays through ``.npz`` files in a temporary directory and leaves with
``os._exit`` before those handlers run. A call costs the child's start (an interpreter, numpy
and pymeshlab's imports).

This file runs as the child's script too, so at module level it imports only numpy and the
standard library.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import numpy as np

__all__ = ["MeshlabError", "read", "write", "self_intersecting_faces", "butterfly_level"]


class MeshlabError(RuntimeError):
    """pymeshlab failed in the child process (its message), or the child could not run."""


# The child runs this file without its directory on sys.path (this package's io.py would shadow the
# standard library's) and without the current directory.
_START = "import runpy, sys; del sys.path[0]; runpy.run_path(sys.argv[1], run_name='__main__')"


def _run(task: str, arrays: dict, **options) -> dict:
    with tempfile.TemporaryDirectory(prefix="cortexflow-meshlab-") as tmp:
        np.savez(os.path.join(tmp, "in.npz"), **arrays)
        with open(os.path.join(tmp, "options.json"), "w") as fh:
            json.dump(options, fh)
        proc = subprocess.run([sys.executable, "-c", _START, os.path.abspath(__file__), task, tmp],
                              capture_output=True, text=True)
        out = os.path.join(tmp, "out.npz")
        if not os.path.exists(out):
            error = os.path.join(tmp, "error.txt")
            if os.path.exists(error):
                with open(error) as fh:
                    raise MeshlabError(fh.read())
            raise MeshlabError(f"pymeshlab's process ended with status {proc.returncode}: "
                               f"{proc.stderr.strip()[-2000:] or 'no message'}")
        with np.load(out) as data:
            return {name: data[name] for name in data.files}


def read(path) -> tuple:
    """(vertices, faces) of a PLY, OBJ, OFF or STL file, as pymeshlab reads them (faces (F, k))."""
    got = _run("read", {}, path=os.path.abspath(path))
    return got["vertices"], got["faces"]


def _mesh(vertices, faces) -> dict:
    """The arrays pymeshlab's Mesh takes: float64 vertices, int32 faces."""
    return {"vertices": np.asarray(vertices, float), "faces": np.asarray(faces).astype(np.int32)}


def write(path, vertices, faces) -> None:
    """Write a triangle mesh in the format of the path's suffix."""
    _run("write", _mesh(vertices, faces), path=os.path.abspath(path))


def self_intersecting_faces(vertices, faces) -> np.ndarray:
    """Indices of the faces that intersect another face (pymeshlab's test)."""
    return _run("self_intersections", _mesh(vertices, faces))["faces"]


def butterfly_level(vertices, faces) -> tuple:
    """One level of pymeshlab's butterfly subdivision: (vertices, faces) as pymeshlab numbers them."""
    got = _run("butterfly", _mesh(vertices, faces))
    return got["vertices"], got["faces"].astype(np.int64)


# --- the child's side -------------------------------------------------------------------------

def _mesh_set(pymeshlab, vertices, faces):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces))
    return ms


def _task(pymeshlab, task, arrays, options):
    if task == "read":
        ms = pymeshlab.MeshSet()
        ms.load_new_mesh(options["path"])
        m = ms.current_mesh()
        return {"vertices": m.vertex_matrix(), "faces": m.face_matrix()}
    ms = _mesh_set(pymeshlab, arrays["vertices"], arrays["faces"])
    if task == "write":
        ms.save_current_mesh(options["path"])
        return {}
    if task == "self_intersections":
        ms.compute_selection_by_self_intersections_per_face()
        return {"faces": np.flatnonzero(ms.current_mesh().face_selection_array())}
    if task == "butterfly":
        ms.meshing_surface_subdivision_butterfly(iterations=1, threshold=pymeshlab.PercentageValue(0))
        return {"vertices": ms.current_mesh().vertex_matrix(), "faces": ms.current_mesh().face_matrix()}
    raise ValueError(f"unknown task {task!r}")


def _child(task: str, tmp: str) -> int:
    try:
        import pymeshlab

        with np.load(os.path.join(tmp, "in.npz")) as data:
            arrays = {name: data[name] for name in data.files}
        with open(os.path.join(tmp, "options.json")) as fh:
            options = json.load(fh)
        result = _task(pymeshlab, task, arrays, options)
        np.savez(os.path.join(tmp, "out.part.npz"), **result)
        os.replace(os.path.join(tmp, "out.part.npz"), os.path.join(tmp, "out.npz"))
        return 0
    except Exception as exc:  # pymeshlab raises its own exception types
        with open(os.path.join(tmp, "error.txt"), "w") as fh:
            fh.write(str(exc) or type(exc).__name__)
        return 1


if __name__ == "__main__":
    code = _child(*sys.argv[-2:])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # before pymeshlab's exit handlers (above)
