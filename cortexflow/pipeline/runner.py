"""Running a whole pipeline from a validated configuration.

:func:`run_pipeline` composes the public steps of :mod:`cortexflow.pipeline.steps`:
mesh -> (per-vertex values | sensors -> interpolation) -> level set -> regularization
of every frame on the chosen backend -> HDF5 -> figures and report. Finished
steps are reused from the cache, a finished output with the same key is left as
it is, and a partial output of an interrupted run is resumed.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import h5py

from .._version import __version__
from ..io import OutputExistsError, partial_path
from . import steps
from ..utils import logger, use_log_level
from .cache import Cache, hash_key
from .config import validate_config

__all__ = ["RunResult", "run_pipeline", "run_key", "EXECUTION_KEYS"]

# keys of [run] that change how, not what, is computed: left out of the run key so that a
# run interrupted on one backend can be resumed on another
EXECUTION_KEYS = ("overwrite", "backend", "workers", "scheduler", "cache", "report", "figures")


@dataclass
class RunResult:
    """What :func:`run_pipeline` did.

    Attributes
    ----------
    output : Path
    status : {'computed', 'resumed', 'up to date'}
    frames : int
    frames_computed : int
        Frames computed by this call (fewer than ``frames`` when resumed).
    report : Path or None
    figures : list of Path
    warnings : list of str
    """

    output: Path
    status: str
    frames: int
    frames_computed: int
    report: Path | None = None
    figures: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


# configuration keys that may name input files (hashed into the run key, listed with SHA-256)
_FILE_KEYS = (("mesh", "path"), ("values", "path"), ("signals", "path"), ("sensors", "montage"))


def _is_file(value):
    return bool(value) and not str(value).startswith(steps.BUILTIN_PREFIX)


def run_key(config: dict) -> str:
    """The hash of everything that determines a run's result: configuration, input files, version."""
    what = {s: dict(t) for s, t in config.items()}
    what["run"] = {k: v for k, v in what["run"].items() if k not in EXECUTION_KEYS}
    files = {}
    for section, key in _FILE_KEYS:
        value = config.get(section, {}).get(key)
        if _is_file(value) and Path(value).is_file():
            files[f"{section}.{key}"] = Path(value)
    return hash_key("cortexflow-run", __version__, what, files)


def _existing_key(path):
    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs.get("run_key", ""))
    except OSError:
        return ""


def run_pipeline(config, *, overwrite=None, backend=None, workers=None, scheduler=None, quiet=False,
                 source="configuration", verbose=None) -> RunResult:
    """Run a pipeline.

    Parameters
    ----------
    config : dict
        A configuration as :func:`cortexflow.pipeline.load_config` returns (or a raw
        dict, validated here).
    overwrite, backend, workers, scheduler : optional
        Override the ``[run]`` values.
    quiet : bool
        No progress bars and no messages but errors (the same as ``verbose="ERROR"``).
    source : str
        Name of the configuration in messages.
    verbose : bool or str, optional
        Log level of this run (see :func:`cortexflow.set_log_level`): at INFO the stages
        say what they do and progress bars are shown; default: the package's level.

    Returns
    -------
    RunResult

    Raises
    ------
    ConfigError, OutputExistsError, PartialMismatchError, MeshError, ValueError, FileNotFoundError
        On bad input; nothing is left behind.
    """
    if "run" not in config or not isinstance(config["run"].get("backend"), str):
        config = validate_config(config, source=source)
    config = json.loads(json.dumps(config))  # a private, JSON-clean copy
    run = config["run"]
    for name, value in (("overwrite", overwrite), ("backend", backend), ("workers", workers),
                        ("scheduler", scheduler)):
        if value is not None:
            run[name] = value
    output = Path(run["output"])
    if not output.parent.is_dir():
        raise FileNotFoundError(f"{source}: run.output: directory {output.parent} does not exist")
    key = run_key(config)
    if output.exists() and not run["overwrite"]:
        if _existing_key(output) == key:
            return RunResult(output, "up to date", 0, 0)
        raise OutputExistsError(f"{output}: output exists (made by another configuration); "
                                "pass --overwrite (or run.overwrite = true) to replace it")
    cache_dir = output.with_name(output.name + ".cache") if run["cache"] else None
    fresh_cache = cache_dir is not None and not cache_dir.exists()
    try:
        with use_log_level("ERROR" if quiet else verbose):
            return _run(config, key, output, Cache(cache_dir), quiet)
    except Exception:
        # bad input or a failed step: leave nothing behind (an interrupt keeps the cache, for resuming)
        if fresh_cache and cache_dir.exists():
            shutil.rmtree(cache_dir)
        raise


def _run(config, key, output, cache, quiet):
    run = config["run"]
    resumed = partial_path(output).exists()

    mesh = steps.load_mesh(config["mesh"]["path"], unit=config["mesh"]["unit"])
    logger.info("mesh %s: %d vertices, %d faces (%s)", mesh.source, len(mesh.vertices), len(mesh.faces), mesh.unit)
    inputs = {s: Path(config[s][k]) for s, k in _FILE_KEYS
              if s in config and _is_file(config[s][k]) and Path(config[s][k]).is_file()}
    warnings = []
    maps, sensors, times = {}, None, None
    if "values" in config:
        vcfg = config["values"]
        data = steps.load_values(vcfg["path"], mesh)
        n_frames = data.shape[0]

        def frame(i):
            return data[i]

        maps[vcfg["name"]] = (frame, vcfg["unit"], "load_values", {"path": Path(vcfg["path"]).name})
        unit = vcfg["unit"]
    else:
        sig, truth, montage, sensors = _eeg_inputs(config, mesh, warnings)
        op = _cached_operator(cache, config, montage, mesh)
        data = sig.data
        n_frames = data.shape[1]
        times = sig.times

        def frame(i):
            return (op @ data[:, i])[:, None]

        maps["interpolated"] = (frame, "V", "interpolate", {"method": config["interpolate"]["method"]})
        if truth is not None:
            maps["truth"] = (lambda i: truth[:, i:i + 1], "V", "synthetic",
                             {"model": "homogeneous sphere", **config["synthetic"]})
        unit = "V"
    levelset = _cached_levelset(cache, mesh, config["levelset"]["spacing"] or None)
    logger.info("level set: %d band nodes at spacing %g %s", len(levelset.band), levelset.spacing, levelset.unit)
    warnings.extend(steps.fold_warnings(levelset))
    reg = config["regularize"]
    regularizer = steps.Regularizer(levelset, reg["flow"], time=reg["time"], fwhm=reg["fwhm"], beta=reg["beta"],
                                    p=reg["p"], epsilon=reg["epsilon"], constraint=reg["constraint"])
    computed = []
    out = steps.write_maps(
        output, key=key, config=config, mesh=mesh, n_frames=n_frames, frame=frame, func=regularizer, maps=maps,
        result=(reg["name"], unit, "regularize", regularizer.parameters), times=times, inputs=inputs,
        sensors=sensors, levelset=steps.levelset_arrays(levelset), warnings=warnings, backend=run["backend"],
        workers=run["workers"] or None, scheduler=run["scheduler"] or None, overwrite=run["overwrite"],
        quiet=quiet, on_frame=computed.append)
    made = steps.render(out, report=run["report"], figures=run["figures"])
    status = "resumed" if resumed else "computed"
    return RunResult(out, status, n_frames, len(computed), made["report"], made["figures"], warnings)


def _eeg_inputs(config, mesh, warnings):
    """Signals (recorded or simulated), ground truth at the vertices if simulated, montage, sensors dict."""
    from ..sensors import align, check_coregistration

    scfg = config["sensors"]
    montage = steps.load_montage(scfg["montage"], unit=scfg["unit"], bads=scfg["bads"] or None)
    if scfg["channels"]:
        keep = scfg["channels"]
        montage = montage.pick(steps.load_montage(keep).names if isinstance(keep, str) else keep)
    truth = None
    if "signals" in config:
        g = config["signals"]
        sig = steps.load_signals(g["path"], layout=g["layout"], sfreq=g["sfreq"], unit=g["unit"],
                                 channels=g["channels"], tmin=g["tmin"], tmax=g["tmax"],
                                 average_reference=g["average_reference"])
        montage, sig = align(montage, sig)
    else:
        from ..synthetic import simulate_eeg

        y = config["synthetic"]
        eeg = simulate_eeg(montage, n_dipoles=y["dipoles"], sfreq=y["sfreq"], n_times=y["frames"],
                           noise=y["noise"] * 1e-6, model=y["model"], seed=y["seed"])
        sig = eeg.signals
        truth = eeg.potentials_at(mesh.vertices, unit=mesh.unit)
    report = check_coregistration(montage, mesh.vertices, mesh.faces, surface_unit=mesh.unit)
    warnings.extend(report.warnings)
    sensors = {"names": list(montage.names), "positions": montage.positions, "data": sig.data.T,
               "sfreq": sig.sfreq}
    return sig, truth, montage, sensors


def _cached_operator(cache, config, montage, mesh):
    key = hash_key("operator", __version__, config["interpolate"], list(montage.names), montage.positions,
                   mesh.vertices, mesh.faces, mesh.unit)
    arrays, _ = cache.get_or_compute(
        "operator", key,
        lambda: {"matrix": steps.sensor_operator(montage, mesh, method=config["interpolate"]["method"])})
    return arrays["matrix"]


def _cached_levelset(cache, mesh, spacing):
    """The mesh's level set, from the cache when the same mesh and spacing were banded before."""
    from ..mesh import MeshLevelSet

    key = hash_key("levelset", __version__, mesh.vertices, mesh.faces, mesh.unit, spacing)
    found = cache.load("levelset", key)
    if found is not None:
        logger.info("level set: from the cache")
        return MeshLevelSet.from_arrays(found)
    logger.info("building the level set of %s", mesh.source or "the mesh")
    ls = steps.build_levelset(mesh, spacing=spacing)
    if len(ls.vertices) != len(mesh.vertices):
        raise ValueError(f"{mesh.source or 'mesh'}: repairing the mesh changed its vertex count "
                         f"({len(mesh.vertices)} -> {len(ls.vertices)}); per-vertex data would no longer "
                         f"match: repair the mesh first (cortexflow.mesh.repair_mesh) and save it")
    cache.store("levelset", key, ls.to_arrays())
    return ls
