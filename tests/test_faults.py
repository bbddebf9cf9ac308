"""Fault injection at the edges of the process: two runs on one output, a kill at every stage,
a full disk, a read-only directory, a file-size limit, a vanished directory, a damaged cache,
orphaned workers, hostile pipeline files and files that are not ours.

Each probe checks what docs/bad-inputs.md promises: no traceback, no hang, no silent
replacement, no code execution, nothing lost. Processes that must die for real (SIGKILL,
a size limit, a full disk) run in a subprocess, so that a crash would show as its exit code.
"""
import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cortexflow import io as cio
from cortexflow.app import cli
from cortexflow.io.safety import lock_path
from cortexflow.mesh import Mesh, write_mesh
from cortexflow.pipeline import Cache, ComputedMap, OutputFile, StoredMap, load_config, write_maps
from cortexflow.pipeline import cache as cache_module
from data_synth.surfaces import icosphere, real_spherical_harmonic

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
V = 50

# a stand-in run (no level set, no numba): `run(output, n_frames, delay, kill_at, ...)` from a subprocess
STAND_IN = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[1])
    import test_faults
    test_faults.main(sys.argv[2:])
""")


def step(frame):
    return 2.0 * frame + 1.0, {"seconds": 0.0, "energy": [3.0, 2.0], "energy_time": [0.0, 1.0]}


class Step:
    """The stand-in flow: sleeps ``delay`` per frame; at frame ``fill_at`` fills the disk (another
    process writing), at frame ``kill_at`` SIGKILLs its own process."""

    def __init__(self, delay=0.0, kill_at=-1, fill_at=-1, filler=None):
        self.delay, self.kill_at, self.fill_at, self.filler = delay, kill_at, fill_at, filler

    def __call__(self, frame):
        i = int(frame[0, 0])
        if i == self.kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        if i == self.fill_at:
            _fill(self.filler)
        time.sleep(self.delay)
        return step(frame)


def _fill(path):
    """Write zeros into ``path`` until the file system is full."""
    with open(path, "wb") as handle:
        try:
            while True:
                handle.write(bytes(1 << 16))
                handle.flush()
        except OSError as err:
            assert err.errno == errno.ENOSPC


def run(output, n_frames=20, key="same-configuration", compress=False, backend="serial", workers=None, **step_args):
    mesh = Mesh(np.arange(V * 3, dtype=float).reshape(V, 3), np.array([[0, 1, 2]]), "mm", "stand-in")
    data = np.arange(n_frames, dtype=float)[:, None, None] * np.ones((1, V, 1))
    out = OutputFile(Path(output), key, {"test": True}, mesh, n_frames, compress=compress)
    return write_maps(out, [StoredMap("input", "", "input", {}, block=lambda a, b: data[a:b])],
                      ComputedMap("out", "", "step", {}, Step(**step_args), lambda i: data[i]), quiet=True,
                      backend=backend, workers=workers)


def main(argv):
    """Command line of the stand-in (run in a subprocess): OUTPUT N_FRAMES [key=value ...]; exit 2 with the
    message on a StorageError, as the command line does."""
    options = dict(a.split("=", 1) for a in argv[2:])
    kinds = {"delay": float, "kill_at": int, "fill_at": int, "compress": lambda t: t == "1", "workers": int}
    options = {k: kinds.get(k, str)(v) for k, v in options.items()}
    if options.get("fill_at") == -2:  # the disk fills while the finished partial file is repacked
        from cortexflow.io import hdf5

        repack, filler = hdf5._repack, options["filler"]
        hdf5._repack = lambda src, dst: (_fill(filler) if src.name == "/maps/out" else None, repack(src, dst))
    if "fsize" in options:
        import resource

        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write then fails with EFBIG instead of killing
        limit = int(options.pop("fsize"))
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    try:
        run(argv[0], int(argv[1]), **options)
    except cio.StorageError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


# subprocesses import this checkout's package, whatever the working directory
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}


def _stand_in(output, n_frames, **options):
    args = [f"{k}={v}" for k, v in options.items()]
    return subprocess.Popen([sys.executable, "-c", STAND_IN, str(HERE), str(output), str(n_frames), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)


def _expected(n_frames):
    return 2.0 * np.arange(n_frames) + 1.0


def _check_complete(output, n_frames):
    res = cio.read(output)
    assert res.complete and res.maps["out"].done.all()
    np.testing.assert_array_equal(res.maps["out"].data[:, 0, 0], _expected(n_frames))
    np.testing.assert_array_equal(res.maps["input"].data[:, 0, 0], np.arange(n_frames))


def _wait_for(condition, seconds=60, proc=None):
    deadline = time.time() + seconds
    while time.time() < deadline:
        if condition():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the process ended early ({proc.returncode}): {proc.stderr.read()}")
        time.sleep(0.05)
    pytest.fail("timed out")


def _frames_done(partial):
    try:
        with h5py.File(partial, "r", locking=False) as f:
            return int(f["maps/out/done"][...].sum())
    except (OSError, KeyError):
        return 0


# -- two runs on one output ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    d = tmp_path_factory.mktemp("sphere")
    v, f = icosphere(2, radius=50.0)
    write_mesh(d / "sphere.obj", v, f)
    y = real_spherical_harmonic(1, 0, v / 50.0)
    np.save(d / "values.npy", y)
    np.save(d / "frames.npy", np.stack([(1 + 0.1 * k) * y for k in range(4)]))
    return d


def _smooth(sphere, out, *extra, values=None, mesh=None):
    return ["smooth", str(mesh or sphere / "sphere.obj"), "--values", str(values or sphere / "values.npy"),
            "--out", str(out), "--flow", "heat", "--time", "10", "--spacing", "8", "--no-report", "--quiet", *extra]


def test_second_run_on_a_live_output_refuses_at_once(tmp_path, sphere, capsys):
    """Run A writes; runs B (same output, another configuration, with and without --overwrite, and a
    stand-in with A's own configuration) refuse at once with exit 3; A's partial file is never touched
    and A's result is A's."""
    out = tmp_path / "r.h5"
    a = _stand_in(out, 30, delay=0.1)
    _wait_for(lambda: _frames_done(cio.partial_path(out)) >= 2, proc=a)
    inode = os.stat(cio.partial_path(out)).st_ino
    for extra in ([], ["--overwrite"]):
        start = time.time()
        assert cli.main(_smooth(sphere, out, *extra)) == cli.EXIT_EXISTS
        assert time.time() - start < 10
        err = capsys.readouterr().err
        assert "another cortexflow run (process" in err and "is writing this output" in err, err
    with pytest.raises(cio.OutputBusyError):
        run(out)  # the same configuration: it must not delete or resume A's partial file either
    assert os.stat(cio.partial_path(out)).st_ino == inode
    assert a.wait(60) == 0, a.stderr.read()
    _check_complete(out, 30)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]


def test_another_thread_is_refused_like_another_process(tmp_path):
    import threading

    out = tmp_path / "r.h5"
    w = cio.Writer(out, key="k", config={})
    errors = []
    thread = threading.Thread(target=lambda: errors.append(pytest.raises(cio.OutputBusyError, run, out, 2)))
    thread.start()
    thread.join()
    assert errors and errors[0].type is cio.OutputBusyError
    w.discard()
    assert list(tmp_path.iterdir()) == []


def test_a_killed_run_does_not_block_the_next(tmp_path):
    """SIGKILL leaves the lock file; the kernel has released the lock, so the next run takes it."""
    out = tmp_path / "r.h5"
    a = _stand_in(out, 20, delay=0.05, kill_at=5)
    assert a.wait(60) == -signal.SIGKILL
    assert lock_path(out).exists() and cio.partial_path(out).exists()
    run(out)
    _check_complete(out, 20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]


# -- a kill at every stage ---------------------------------------------------------------------------
_KILL_IN = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, sys.argv[1])
    import test_faults
    from cortexflow.io import hdf5
    stage = sys.argv[3]

    def kill(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)

    if stage == "setup":
        hdf5.Writer.mark_ready = kill
    elif stage == "repack":  # killed when the second map's turn comes
        real = hdf5._repack
        hdf5._repack = lambda src, dst: kill() if src.name == "/maps/out" else real(src, dst)
    elif stage == "publish":
        real_unlink = os.unlink
        os.unlink = lambda path, *a, **k: kill() if str(path).endswith(".partial") else real_unlink(path, *a, **k)
    test_faults.run(sys.argv[2], 12, compress=stage == "repack")
""")


@pytest.mark.parametrize("stage", ["setup", "repack", "publish"])
def test_kill_at_every_stage_then_resume(tmp_path, stage):
    """SIGKILL while setting up, while repacking for compression, and between the publishing link and
    the removal of the partial file: the next run finishes with every frame right (the kill during
    frames is tests/test_pipeline_resume.py's and test_a_killed_run_does_not_block_the_next)."""
    out = tmp_path / "r.h5"
    proc = subprocess.run([sys.executable, "-c", _KILL_IN, str(HERE), str(out), stage], capture_output=True,
                          text=True, timeout=120, env=ENV)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    if stage == "publish":
        assert out.exists() and os.path.samefile(out, cio.partial_path(out))  # published, not yet tidied
        with pytest.raises(cio.OutputExistsError):  # the next run tidies the second name and keeps the output
            run(out, 12)
    else:
        assert not out.exists()
        run(out, 12, compress=stage == "repack")
    _check_complete(out, 12)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5"]


# -- files that are not ours, targets that appear meanwhile, inputs as outputs --------------------------
def test_a_target_that_appears_meanwhile_is_not_replaced(tmp_path):
    out = tmp_path / "r.h5"
    w = cio.Writer(out, key="k", config={})
    w.create_map("m", 2, 3, 1)
    w.mark_ready()
    for i in range(2):
        w.write_frame("m", i, np.full((3, 1), float(i)))
    out.write_bytes(b"someone else's file")
    with pytest.raises(cio.OutputExistsError, match="appeared there while this run was writing"):
        with w:
            w.finish()
    assert out.read_bytes() == b"someone else's file"
    assert cio.read(cio.partial_path(out)).complete  # the finished result is kept
    out.unlink()
    w = cio.Writer(out, key="k", config={})  # the same run again: nothing to compute, published
    assert w.resumed and w.done("m").all()
    w.finish()
    assert cio.read(out).maps["m"].data[1, 0, 0] == 1.0


def test_a_replaced_target_is_not_overwritten(tmp_path):
    """With overwrite, the cortexflow file that was there at the start is replaced, not another one put
    there meanwhile."""
    out = tmp_path / "r.h5"
    run(out, 3)
    w = cio.Writer(out, key="other", config={}, overwrite=True)
    w.create_map("m", 1, 3, 1)
    w.mark_ready()
    w.write_frame("m", 0, np.zeros((3, 1)))
    os.replace(out, tmp_path / "moved.h5")
    out.write_bytes(b"new")
    with pytest.raises(cio.OutputExistsError, match="appeared"):
        with w:
            w.finish()
    assert out.read_bytes() == b"new"


@pytest.mark.parametrize("content", [b"precious notes", None])
def test_a_file_that_is_not_cortexflow_is_never_replaced(tmp_path, sphere, capsys, content):
    out = tmp_path / "notes.h5"
    if content is None:
        with h5py.File(out, "w") as f:
            f["x"] = np.arange(3)
        content = out.read_bytes()
    else:
        out.write_bytes(content)
    assert cli.main(_smooth(sphere, out, "--overwrite")) == cli.EXIT_EXISTS
    assert "is not a cortexflow file; cortexflow never replaces it" in capsys.readouterr().err
    assert out.read_bytes() == content
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.h5"]


def test_files_beside_the_output_that_are_not_ours_are_kept(tmp_path):
    out = tmp_path / "r.h5"
    for path in (cio.partial_path(out), lock_path(out)):
        path.write_bytes(b"not ours")
        with pytest.raises(FileExistsError, match="cortexflow never"):
            run(out, 2)
        assert path.read_bytes() == b"not ours"
        path.unlink()
    elsewhere = tmp_path / "elsewhere"
    cio.partial_path(out).symlink_to(elsewhere)  # dangling: writing through it would create elsewhere
    with pytest.raises(FileExistsError, match="is a symbolic link"):
        run(out, 2)
    assert not elsewhere.exists()


@pytest.mark.parametrize("which", ["values", "mesh"])
def test_an_input_is_never_the_output(tmp_path, sphere, capsys, which):
    src = tmp_path / ("v.npy" if which == "values" else "m.obj")
    src.write_bytes((sphere / ("values.npy" if which == "values" else "sphere.obj")).read_bytes())
    before = src.read_bytes()
    assert cli.main(_smooth(sphere, src, "--overwrite", **{which: src})) == cli.EXIT_BAD_INPUT
    assert "is a file this run writes" in capsys.readouterr().err
    assert src.read_bytes() == before


# -- the operating system refuses -------------------------------------------------------------------
@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs (needs root and a kernel that lets this process mount)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({proc.stderr.strip() or 'mount failed'}): the full-disk "
                    "probes need root in a namespace that allows mounts")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=True)


def test_full_disk_is_refused_before_the_frames(small_disk, capsys, sphere):
    """The maps need more than the disk has: refused before the first frame, with the numbers."""
    many = small_disk.parent / "many.npy"
    np.save(many, np.repeat(np.load(sphere / "frames.npy"), 500, axis=0))  # 2000 frames: 2 x 2.6 MB of maps
    assert cli.main(_smooth(sphere, small_disk / "r.h5", values=many)) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "needs about" in err and "free in" in err and "Traceback" not in err, err
    assert list(small_disk.iterdir()) == []


@pytest.mark.parametrize("compress", [False, True])
def test_disk_filling_during_the_run_fails_cleanly_and_resumes(small_disk, compress):
    """Another process fills the disk mid-run (after the free-space check): a one-line error, exit 2,
    no crash; the partial file keeps every finished frame, and the same run resumes once space is
    freed. With compression the repack fails instead: no temporary file is left, the complete partial
    file is kept, and the rerun only publishes it."""
    out = small_disk / "r.h5"
    filler = small_disk / "filler"
    n = 400  # 2 x 400 x 50 x 8 bytes = 320 kB of maps
    proc = _stand_in(out, n, fill_at=-2 if compress else 100, filler=filler, compress=int(compress))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert "No space left on device" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "r.h5.partial is kept" in err
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler", "r.h5.partial"]
    done = _frames_done(cio.partial_path(out))
    assert done == (n if compress else 100)
    kept = cio.read(cio.partial_path(out), maps=["out"]).maps["out"]
    np.testing.assert_array_equal(kept.data[kept.done, 0, 0], _expected(n)[kept.done])
    filler.unlink()
    run(out, n, compress=compress)
    _check_complete(out, n)
    assert sorted(p.name for p in small_disk.iterdir()) == ["r.h5"]


def test_full_disk_during_the_cache_store_only_loses_the_cache(small_disk):
    _fill(small_disk / "filler")
    cache = Cache(small_disk / "c")
    cache.store("step", "k" * 40, {"a": np.zeros(100000)})
    assert cache.load("step", "k" * 40) is None
    assert not (small_disk / "c").exists() or not list((small_disk / "c").iterdir())


def test_read_only_directory(small_disk, sphere, capsys):
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    assert cli.main(_smooth(sphere, small_disk / "r.h5")) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"{small_disk / 'r.h5.lock'}: cannot write: Read-only file system" in err, err
    assert "Traceback" not in err
    assert list(small_disk.iterdir()) == []


def test_permission_denied(tmp_path):
    """A directory this user may not write to (as root, the probe runs without CAP_DAC_OVERRIDE)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    script = textwrap.dedent("""
        import sys
        from cortexflow import io as cio
        try:
            cio.Writer(sys.argv[1], key="k", config={})
        except cio.StorageError as err:
            print(err)
    """)
    command = [sys.executable, "-c", script, str(locked / "r.h5")]
    if os.geteuid() == 0:  # root writes anywhere: drop that privilege for the probe
        if subprocess.run(["setpriv", "--help"], capture_output=True).returncode != 0:
            pytest.skip("running as root without setpriv: cannot drop the override of file permissions")
        command = ["setpriv", "--inh-caps=-dac_override", "--bounding-set=-dac_override", *command]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=60, env=ENV)
    assert f"{locked / 'r.h5.lock'}: cannot write: Permission denied" in proc.stdout, proc.stderr
    assert list(locked.iterdir()) == []


@pytest.mark.parametrize("limit", [20_000, 200_000])
def test_file_size_limit(tmp_path, limit):
    """RLIMIT_FSIZE with SIGXFSZ ignored: the write that crosses the limit fails with EFBIG; one line,
    exit 2, no crash, nothing left. (The partial file's storage is allocated, sparse, when it is set up,
    so any limit below the output's size (about 330 kB here) is met then, before the first frame.)"""
    out = tmp_path / "r.h5"
    proc = _stand_in(out, 400, fsize=limit)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert "r.h5.partial: cannot write: File too large (the file-size limit of this process" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_disk_full_while_rendering_leaves_no_half_figure(tmp_path, sphere, capsys, monkeypatch):
    """The results are published; a figure that cannot be written is removed, and the message says where
    the results are."""
    from cortexflow.viz import figures

    def full(fig, path):
        Path(path).write_bytes(b"\x89PNG half")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(figures, "save", full)
    out = tmp_path / "r.h5"
    argv = [a for a in _smooth(sphere, out) if a != "--no-report"]
    assert cli.main(argv) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"{tmp_path / 'r_maps.png'}: cannot write: No space left on device" in err, err
    assert f"(the results are complete in {out})" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.h5", "r.h5.cache"]
    assert cio.read(out).complete
    monkeypatch.undo()
    assert cli.main(argv) == 0  # up to date: only the figures and report are made
    assert {"r_maps.png", "r.html"} <= {p.name for p in tmp_path.iterdir()}


def test_output_directory_removed_while_writing(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    w = cio.Writer(d / "r.h5", key="k", config={})
    w.create_map("m", 1, 3, 1)
    w.mark_ready()
    w.write_frame("m", 0, np.zeros((3, 1)))
    for p in d.iterdir():
        p.unlink()
    d.rmdir()
    with pytest.raises(cio.StorageError, match=r"r\.h5: cannot write: No such file or directory \(was the output "
                                               r"directory removed\?\)"):
        with w:
            w.finish()


# -- the cache -------------------------------------------------------------------------------------
def test_damaged_cache_entry_is_recomputed(tmp_path, sphere, monkeypatch):
    """A cut, a garbage and a tampered entry (a valid zip whose content changed): each is found,
    removed, recomputed and stored again; the run succeeds every time."""
    import logging

    from cortexflow.utils import logger

    said = []
    handler = logging.Handler()
    handler.emit = lambda record: said.append(record.getMessage())
    monkeypatch.setattr(logger, "handlers", [*logger.handlers, handler])
    out = tmp_path / "r.h5"
    assert cli.main(_smooth(sphere, out)) == 0
    entry = next((tmp_path / "r.h5.cache").glob("levelset-*.npz"))
    good = entry.read_bytes()

    def rerun():
        said.clear()
        assert cli.main([a for a in _smooth(sphere, out, "--overwrite") if a != "--quiet"]) == 0
        with np.load(entry) as npz:  # recomputed and stored again, whole
            arrays = {k: npz[k] for k in npz.files}
        assert str(arrays.pop("__sha256__")) == cache_module._checksum(arrays)
        return " ".join(said)

    for damage in (good[: len(good) // 2], b"garbage"):
        entry.write_bytes(damage)
        assert "damaged cache entry, unreadable" in rerun()
    with np.load(entry) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["spacing"] = arrays["spacing"] * 2
    np.savez(entry, **arrays)
    assert "its checksum does not match its content" in rerun()


# -- workers die with their parent -----------------------------------------------------------------
def _children(pid):
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except FileNotFoundError:
        pytest.skip("no /proc/PID/task/PID/children on this system")


def _alive(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_processes_workers_die_with_their_parent(tmp_path):
    out = tmp_path / "r.h5"
    proc = _stand_in(out, 200, delay=0.2, backend="processes", workers=2)
    _wait_for(lambda: _frames_done(cio.partial_path(out)) >= 2, proc=proc)
    workers = [c for c in _children(proc.pid) if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(workers) == 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)


# -- hostile pipeline files --------------------------------------------------------------------------
_TOML = """[run]
output = "{output}"
report = false
[mesh]
path = "{mesh}"
[levelset]
spacing = 8.0
[values]
path = "{values}"
[regularize]
flow = "heat"
time = 10.0
"""


def test_run_out_dir_keeps_everything_there(tmp_path, sphere):
    """--out DIR: the output, its cache and report go to DIR; nothing is written beside the pipeline."""
    pipe = tmp_path / "pipe"
    pipe.mkdir()
    toml = pipe / "p.toml"
    toml.write_text(_TOML.format(output="sub/r.h5", mesh=sphere / "sphere.obj", values=sphere / "values.npy"))
    target = tmp_path / "target"
    target.mkdir()
    assert cli.main(["run", str(toml), "--out", str(target), "--quiet"]) == 0
    assert sorted(p.name for p in pipe.iterdir()) == ["p.toml"]
    assert {"r.h5", "r.h5.cache"} <= {p.name for p in target.iterdir()}


@pytest.mark.parametrize("name", ["eeg_to_cortex_beltrami.toml", "thickness_denoise.toml"])
def test_lab_pipelines_write_under_out(tmp_path, name):
    cfg = load_config(ROOT / "pipelines" / name, out_dir=tmp_path)
    assert Path(cfg["run"]["output"]).parent == tmp_path.resolve()


def test_scheduler_comes_from_the_operator(tmp_path, sphere, monkeypatch):
    """The environment's scheduler reaches the dask backend; a pipeline file cannot set one."""
    from cortexflow.pipeline import backends

    seen = []

    def fake_dask(func, get_frame, todo, on_result, workers, scheduler, window, bar):
        seen.append(scheduler)
        for i in todo:
            on_result(i, *func(get_frame(i)))

    monkeypatch.setattr(backends, "_run_dask", fake_dask)
    monkeypatch.setenv("CORTEXFLOW_DASK_SCHEDULER", "tls://scheduler.example:8786")
    out = tmp_path / "r.h5"
    assert cli.main(_smooth(sphere, out, "--backend", "dask")) == 0
    assert seen == ["tls://scheduler.example:8786"]
    assert cli.main(_smooth(sphere, out, "--overwrite", "--scheduler", "tls://other:8786")) == 0
    assert seen[-1] == "tls://other:8786"
    assert "scheduler" not in cio.read(out).config["run"]  # the operator's address is not stored
