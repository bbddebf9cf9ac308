"""Running a whole pipeline from a validated configuration.

:func:`run_pipeline` composes the public steps of :mod:`cortexflow.pipeline.steps`:
mesh -> (per-vertex values | sensors -> interpolation) -> level set -> regularization
of every frame on the chosen backend -> HDF5 -> figures and report. Finished
steps are reused from the cache, a finished output with the same key is left as
it is, and a partial output of an interrupted run is resumed.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .._version import __version__
from ..io import FORMAT, OutputExistsError, partial_path
from ..io.hdf5 import drop_published_partial
from ..io.safety import StorageError, output_lock
from . import steps
from ..mesh.recording import is_linear, joint_flow, regularize_operator, regularize_recording, subspace
from ..sensors.coregistration import SCALP_MEDIAN_MAX, SCALP_SENSOR_MAX
from ..sensors.interpolation import EEG_MAP_MEANING
from ..utils import logger, use_log_level
from .cache import Cache, hash_key
from ..mesh.budget import FLOW_BYTES_PER_NODE_CHANNEL, SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL, channels_that_fit
from ..utils.budget import format_bytes, parse_bytes
from .config import SCHEDULER_ENV, ConfigError, validate_config

__all__ = ["RunResult", "run_pipeline", "run_key", "EXECUTION_KEYS"]

# keys of [run] that change how, not what, is computed: left out of the run key so that a
# run interrupted on one backend can be resumed on another
EXECUTION_KEYS = ("overwrite", "backend", "workers", "cache", "report", "figures", "compress", "max_memory",
                  "max_steps")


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
    seconds : dict
        Wall time of each stage (``mesh``, ``inputs``, ``operator``, ``level sets``,
        ``flow``, ``write``, ``render``; the flow of frame-by-frame runs is in ``write``).
    rank : int or None
        The rank kept by a joint run.
    levelset : SurfaceLevelSet or None
        The level sets the run used (None when the output was up to date).
    cached : tuple of str
        The steps taken from the run's cache instead of computed (``"levelset"``, ``"operator"``,
        ``"recording"``: a rerun after an interruption or with ``--overwrite``); their ``seconds``
        are those of loading them.
    """

    output: Path
    status: str
    frames: int
    frames_computed: int
    report: Path | None = None
    figures: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    rank: int | None = None
    levelset: object = None
    cached: tuple = ()


class _Stages:
    """Times the stages of a run and says what each did (at INFO)."""

    def __init__(self):
        self.seconds = {}

    @contextlib.contextmanager
    def __call__(self, name):
        start = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


# configuration keys that may name input files (hashed into the run key, listed with SHA-256)
_FILE_KEYS = (("mesh", "path"), ("values", "path"), ("signals", "path"), ("sensors", "montage"),
              ("sensors", "trans"), ("sensors", "scalp"), ("mask", "path"))


def _input_files(config) -> dict:
    """``{(section, key, n): Path}`` of the input files a configuration names (n counts the files of
    a list, e.g. two hemispheres; 0 for a single file); built-in names are no files."""
    out = {}
    for section, key in _FILE_KEYS:
        value = config.get(section, {}).get(key)
        for n, item in enumerate(value if isinstance(value, list) else [value]):
            if section == "mask" and item and not Path(item).is_file():
                item = str(item).rpartition(":")[0] or item  # an annotation with region names: FILE:name,name
            if item and not str(item).startswith(steps.BUILTIN_PREFIX) and Path(item).is_file():
                out[(section, key, n)] = Path(item)
    return out


def run_key(config: dict) -> str:
    """The hash of everything that determines a run's result: configuration, input files, version."""
    what = {s: dict(t) for s, t in config.items()}
    what["run"] = {k: v for k, v in what["run"].items() if k not in EXECUTION_KEYS}
    files = {f"{s}.{k}" + (f"[{n}]" if n else ""): path for (s, k, n), path in _input_files(config).items()}
    return hash_key("cortexflow-run", __version__, what, files)


def _existing_key(path):
    """The run key of a cortexflow file, or None for any other file."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return str(f.attrs.get("run_key", "")) if f.attrs.get("format") == FORMAT else None
    except OSError:
        return None


def run_pipeline(config, *, overwrite=None, backend=None, workers=None, scheduler=None, quiet=False,
                 source="configuration", verbose=None) -> RunResult:
    """Run a pipeline.

    Parameters
    ----------
    config : dict
        A configuration as :func:`cortexflow.pipeline.load_config` returns (or a raw
        dict, validated here).
    overwrite, backend, workers : optional
        Override the ``[run]`` values.
    scheduler : str or distributed.Client, optional
        The Dask scheduler of the ``dask`` backend (a pipeline file cannot name one);
        default: the environment variable ``CORTEXFLOW_DASK_SCHEDULER``, else a local cluster.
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
    ConfigError, OutputExistsError, OutputBusyError, PartialMismatchError, MeshError, ValueError, OSError
        On bad input (nothing is left behind) or a failure of the operating system.
    """
    if "run" not in config or not isinstance(config["run"].get("backend"), str):
        config = validate_config(config, source=source)
    config = json.loads(json.dumps(config))  # a private, JSON-clean copy
    run = config["run"]
    for name, value in (("overwrite", overwrite), ("backend", backend), ("workers", workers)):
        if value is not None:
            run[name] = value
    if scheduler is not None and run["backend"] != "dask":
        raise ConfigError(f"{source}: a Dask scheduler was given for the {run['backend']!r} backend, which would "
                          f"ignore it; use backend 'dask' (--backend dask) or give no scheduler")
    if run["backend"] == "dask" and scheduler is None:
        scheduler = os.environ.get(SCHEDULER_ENV) or None
    if run["workers"] and run["backend"] == "serial":
        raise ConfigError(f"{source}: run.workers: the serial backend runs every frame in this process (workers "
                          f"= {run['workers']} would be ignored); use backend 'processes' or 'dask'")
    output = Path(run["output"])
    if not output.parent.is_dir():
        raise FileNotFoundError(f"{source}: run.output: directory {output.parent} does not exist")
    _refuse_inputs_as_outputs(config, output, source)
    key = run_key(config)
    with output_lock(output):  # held from the first write (the cache) to the last (the report)
        drop_published_partial(output)
        if output.exists():
            found = _existing_key(output)
            if found is None:  # refused before any work, --overwrite or not
                raise OutputExistsError(f"{output}: exists and is not a cortexflow file; cortexflow never replaces "
                                        f"it, with or without --overwrite (move it away or choose another output)")
            if found == key and not run["overwrite"]:
                report = output.with_suffix(".html")
                if run["report"] and not report.exists():  # a run stopped while rendering (e.g. a full disk)
                    made = steps.render(output, report=True, figures=run["figures"])
                    return RunResult(output, "up to date", 0, 0, made["report"], made["figures"])
                return RunResult(output, "up to date", 0, 0)
            if not run["overwrite"]:
                raise OutputExistsError(f"{output}: output exists (made by another configuration); "
                                        "pass --overwrite (or run.overwrite = true) to replace it")
        cache_dir = output.with_name(output.name + ".cache") if run["cache"] else None
        fresh_cache = cache_dir is not None and not cache_dir.exists()
        try:
            with use_log_level("ERROR" if quiet else verbose):
                return _run(config, key, output, Cache(cache_dir), quiet, scheduler)
        except Exception as err:
            # bad input or a failed step: leave nothing behind (an interrupt, or a failure of the operating
            # system that kept the partial file or came after publishing, keeps the cache too)
            kept = isinstance(err, StorageError) and (partial_path(output).exists() or output.exists())
            if fresh_cache and cache_dir.exists() and not kept:
                shutil.rmtree(cache_dir, ignore_errors=True)
            raise


def _written_beside(output):
    """What a run writes next to its output: its partial, temporary and lock files, cache, report, figures."""
    names = [output.name + s for s in (".partial", ".tmp", ".lock", ".cache")] + [output.stem + ".html"]
    return [output] + [output.with_name(n) for n in names]


def _refuse_inputs_as_outputs(config, output, source):
    """An input file that the run would write over (the output, or a file beside it) is refused."""
    outputs = _written_beside(output)
    for (section, key, _), path in _input_files(config).items():
        for out in outputs:
            hit = out.exists() and os.path.samefile(path, out)
            figure = path.parent.resolve() == output.parent.resolve() and path.name.startswith(output.stem + "_") \
                and path.suffix == ".png"
            if hit or figure:
                raise ConfigError(f"{source}: {section}.{key}: the input {path} is a file this run writes "
                                  f"({out.name if hit else 'a figure of ' + output.name}); choose another output")


def _run(config, key, output, cache, quiet, scheduler):
    run = config["run"]
    resumed = partial_path(output).exists()
    stage = _Stages()
    with stage("mesh"):
        mesh = steps.load_mesh(config["mesh"]["path"], unit=config["mesh"]["unit"])
    logger.info("mesh %s: %d vertices, %d faces (%s)", mesh.source, len(mesh.vertices), len(mesh.faces), mesh.unit)
    inputs = {s + (f" {n + 1}" if n else ""): path for (s, _, n), path in _input_files(config).items()}
    warnings = []
    reg = config["regularize"]
    sensors = times = computed = None
    # inputs first: bad signals (NaN, flat, channels that do not match) fail before the level sets
    with stage("inputs"):
        if "values" in config:
            vcfg = config["values"]
            data = steps.load_values(vcfg["path"], mesh, layout=vcfg["layout"])
            channels, held = data.shape[2], data.nbytes
        else:
            sig, truth, montage, sensors = _eeg_inputs(config, mesh, warnings)
            channels = len(montage.names)
            # the flow runs on the subspace's columns; a linear flow without a rank tolerance on the operator's,
            # as few at once as the memory needs (one at the least)
            if _as_operator(reg):
                channels = 1
            elif reg["coupling"] == "joint":
                channels = len(subspace(sig.data, reg["rank_tolerance"], sig.source)[1])
            held = sig.data.nbytes + len(mesh.vertices) * len(montage.names) * 8
    budget = {"max_memory": parse_bytes(run["max_memory"]) if run["max_memory"] else None, "channels": channels,
              "extra_bytes": held, "bytes_per_channel": _flow_bytes(reg)}
    with stage("level sets"):
        levelset = _cached_levelset(cache, mesh, config["levelset"]["spacing"] or None, budget)
    logger.info("level sets: %d band nodes at spacing %g %s (%s)", levelset.band_size, levelset.spacing,
                levelset.unit, ", ".join(levelset.names))
    warnings.extend(steps.fold_warnings(levelset))
    if "mask" in config:
        mask = steps.load_mask(config["mask"]["path"], mesh)
        levelset = levelset.with_mask(mask)
        logger.info("mask: the flows run on %d of %d vertices; the others keep their values", mask.sum(), len(mask))
    regularizer = steps.Regularizer(levelset, reg["flow"], time=reg["time"], fwhm=reg["fwhm"], beta=reg["beta"],
                                    p=reg["p"], epsilon=reg["epsilon"], constraint=reg["constraint"],
                                    max_steps=run["max_steps"], tolerance=reg["tolerance"],
                                    scheme=reg["scheme"], max_stages=reg["max_stages"])
    if "mask" in config:
        regularizer.parameters["mask"] = config["mask"]["path"]
    if "values" in config:
        n_frames = data.shape[0]
        maps = [steps.StoredMap(vcfg["name"], vcfg["unit"], "load_values", {"path": Path(vcfg["path"]).name},
                                data.shape[2], block=lambda a, b: data[a:b])]
        computed = steps.ComputedMap(reg["name"], vcfg["unit"], "regularize", regularizer.parameters, regularizer,
                                     lambda i: data[i])
    else:
        with stage("operator"):
            op = _cached_operator(cache, config, montage, mesh)
        X = sig.data
        n_frames, times = X.shape[1], sig.times
        maps = [steps.StoredMap("interpolated", "V", "interpolate", {"method": config["interpolate"]["method"]},
                                factors=(op, X), attrs={"description": EEG_MAP_MEANING})]
        if truth is not None:
            maps.append(steps.StoredMap("truth", "V", "synthetic", {"model": config["synthetic"]["model"],
                                                                      **config["synthetic"]}, factors=truth))
        if reg["coupling"] == "joint" or is_linear(regularizer.flow):
            with stage("flow"):
                maps.append(_regularized_recording(cache, config, levelset, regularizer, op, X, budget))
        else:
            computed = steps.ComputedMap(reg["name"], "V", "regularize", {**regularizer.parameters,
                                                                          "coupling": "frame"},
                                         regularizer, lambda i: (op @ X[:, i])[:, None],
                                         attrs={"description": _REGULARIZED_MEANING})
    out = steps.OutputFile(output, key, config, mesh, n_frames, inputs, times, sensors, levelset, warnings,
                           dtype=run["dtype"], compress=run["compress"], overwrite=run["overwrite"])
    done = []
    with stage("write"):
        path = steps.write_maps(out, maps, computed, backend=run["backend"], workers=run["workers"] or None,
                                scheduler=scheduler, quiet=quiet, on_frame=done.append)
    with stage("render"):
        made = steps.render(path, report=run["report"], figures=run["figures"])
    logger.info("stages (s): %s", ", ".join(f"{k} {v:.1f}" for k, v in stage.seconds.items()))
    status = "resumed" if resumed else "computed"
    frames_computed = len(done) if computed is not None else (0 if resumed else n_frames)
    rank = maps[-1].attrs.get("rank") if computed is None and "values" not in config else None
    return RunResult(path, status, n_frames, frames_computed, made["report"], made["figures"], warnings,
                     stage.seconds, rank, levelset, tuple(cache.hits))


def _as_operator(reg) -> bool:
    """Whether a recording's regularized map is kept as the linear flow's regularized operator (V x C: every
    frame exact, reusable): a linear flow without a rank tolerance; otherwise the flow runs, like the joint
    flows, on the r columns of the signals' subspace."""
    from ..flows import flow_from_name

    return is_linear(flow_from_name(reg["flow"], reg["beta"], reg["p"], reg["epsilon"])) and not reg["rank_tolerance"]


def _regularized_recording(cache, config, levelset, regularizer, op, X, budget):
    """The regularized map of a recording as factors: a linear flow as an operator, else the joint flow
    in the sensor subspace (cached: a rerun after an interruption does not repeat the flow).
    ``budget``: the run's memory check (limit, inputs held, the flow's bytes per node and channel), which
    sets the operator's columns per run."""
    reg = config["regularize"]
    T = X.shape[1]
    linear = _as_operator(reg)
    key = hash_key("recording", __version__, reg, config.get("mask"), levelset.vertices, levelset.faces,
                   levelset.spacing, op, X)

    def compute():
        logger.info("regularizing the recording (%s flow, %s): %d sensor columns on %d band nodes", reg["flow"],
                    "the operator" if linear else "the sensor subspace", op.shape[1], levelset.band_size)
        if linear:
            columns = channels_that_fit(levelset.band_size, op.shape[1], budget["max_memory"],
                                        extra_bytes=budget["extra_bytes"],
                                        bytes_per_channel=budget["bytes_per_channel"])
            if columns < op.shape[1]:
                logger.info("the operator's %d columns in runs of %d (memory: %s a column)", op.shape[1], columns,
                            format_bytes(budget["bytes_per_channel"] * levelset.band_size))
            R, results = regularize_operator(levelset, op, regularizer.flow, regularizer.time,
                                             max_steps=regularizer.max_steps, tolerance=regularizer.tolerance,
                                             scheme=regularizer.scheme, max_stages=regularizer.max_stages,
                                             columns=columns)
            return {"spatial": R, "temporal": X, **_energies(results)}
        flow, time = joint_flow(regularizer.flow, regularizer.time, T)
        f = regularize_recording(levelset, op, X, flow, time, rank_tolerance=reg["rank_tolerance"],
                                 max_steps=regularizer.max_steps, tolerance=regularizer.tolerance,
                                 scheme=regularizer.scheme, max_stages=regularizer.max_stages)
        return {"spatial": f.spatial, "temporal": f.temporal, "singular_values": f.singular_values,
                "discarded": np.float64(f.discarded), **_energies(f.results)}

    a, hit = cache.get_or_compute("recording", key, compute)
    if hit:
        logger.info("regularized recording: from the cache")
    factors = (a["spatial"], a["temporal"]) + ((a["singular_values"],) if "singular_values" in a else ())
    attrs = {"coupling": "operator" if linear else "joint", "description": _REGULARIZED_MEANING}
    if not linear:
        attrs.update(rank=int(len(a["singular_values"])), rank_tolerance=float(reg["rank_tolerance"]),
                     discarded=float(a["discarded"]))
    params = {**regularizer.parameters, "coupling": attrs["coupling"]}
    diagnostics = {k: a[k] for k in ("energy", "energy_time")}
    return steps.StoredMap(reg["name"], "V", "regularize", params, factors=factors, attrs=attrs,
                           diagnostics=diagnostics)


_REGULARIZED_MEANING = "The interpolated map regularized along the cortex (still a scalp potential). " \
                       + EEG_MAP_MEANING


def _energies(results):
    """The runs' energy curves (one row per part), resampled to a common length."""
    S = 32
    curves = np.full((len(results), S), np.nan)
    grid = np.full((len(results), S), np.nan)
    for k, r in enumerate(results):
        if len(r.energies):
            grid[k] = np.linspace(r.times[0], r.times[-1], S)
            curves[k] = np.interp(grid[k], r.times, r.energies)
    return {"energy": curves, "energy_time": grid}


def _eeg_inputs(config, mesh, warnings):
    """Signals (recorded or simulated), ground truth factors at the vertices if simulated, montage, sensors."""
    from ..sensors import align, check_coregistration, read_transform

    scfg = config["sensors"]
    # no montage named: the positions digitized in the recording itself
    montage = steps.load_montage(scfg["montage"] or config["signals"]["path"], unit=scfg["unit"],
                                 bads=scfg["bads"] or None)
    if scfg["channels"]:
        keep = scfg["channels"]
        montage = montage.pick(steps.load_montage(keep).names if isinstance(keep, str) else keep)
    if "signals" in config:
        g = config["signals"]
        sig = steps.load_signals(g["path"], layout=g["layout"], sfreq=g["sfreq"], unit=g["unit"],
                                 channels=g["channels"], tmin=g["tmin"], tmax=g["tmax"],
                                 average_reference=g["average_reference"])
        montage, sig = align(montage, sig)
    report = check_coregistration(montage, mesh.vertices, mesh.faces, surface_unit=mesh.unit,
                                  transform=read_transform(scfg["trans"]) if scfg["trans"] else None,
                                  scalp=_scalp(scfg, mesh))
    warnings.extend(report.warnings)
    montage = report.montage  # in the surface's frame
    truth = None
    if "signals" not in config:
        from ..synthetic import simulate_eeg

        y = config["synthetic"]
        eeg = simulate_eeg(montage, n_dipoles=y["dipoles"], sfreq=y["sfreq"], n_times=y["frames"],
                           noise=y["noise"] * 1e-6, model=y["model"], seed=y["seed"])
        sig = eeg.signals
        truth = eeg.potential_factors(mesh.vertices, unit=mesh.unit)
    sensors = {"names": list(montage.names), "positions": montage.positions, "data": sig.data.T,
               "sfreq": sig.sfreq, "distance_to_surface": report.distances}
    if report.scalp_distances is not None:
        sensors["distance_to_scalp"] = report.scalp_distances
        sensors["attrs"] = {"scalp_median_max": SCALP_MEDIAN_MAX, "scalp_sensor_max": SCALP_SENSOR_MAX}
    return sig, truth, montage, sensors


def _scalp(scfg, mesh):
    """The head surface for the coregistration check: the configured one, MNE's fsaverage head for the
    built-in fsaverage5 surfaces, else none."""
    from ..sensors import fsaverage_scalp, read_scalp

    if scfg["scalp"]:
        return read_scalp(scfg["scalp"], unit=mesh.unit)
    return fsaverage_scalp() if str(mesh.source).startswith(steps.BUILTIN_PREFIX) else None


def _cached_operator(cache, config, montage, mesh):
    key = hash_key("operator", __version__, config["interpolate"], list(montage.names), montage.positions,
                   mesh.vertices, mesh.faces, mesh.unit)
    def compute():
        logger.info("sensor operator: %s interpolation of %d channels onto %d vertices",
                    config["interpolate"]["method"], len(montage.names), len(mesh.vertices))
        return {"matrix": steps.sensor_operator(montage, mesh, method=config["interpolate"]["method"])}

    arrays, hit = cache.get_or_compute("operator", key, compute)
    if hit:
        logger.info("sensor operator: from the cache")
    return arrays["matrix"]


def _flow_bytes(reg):
    """The flow's bytes per node and channel for the memory check: the semi-implicit scheme keeps more."""
    from ..flows import PHarmonic, flow_from_name

    scheme = reg.get("scheme")
    if scheme is None and reg["coupling"] != "joint" and reg["constraint"] in (None, "none"):
        flow = flow_from_name(reg["flow"], reg["beta"], reg["p"], reg["epsilon"])
        # p < 2 on a band: the compact stencil, whose default scheme is semi-implicit
        scheme = "semi-implicit" if isinstance(flow, PHarmonic) and flow.p < 2 else None
    return SEMI_IMPLICIT_BYTES_PER_NODE_CHANNEL if scheme == "semi-implicit" else FLOW_BYTES_PER_NODE_CHANNEL


def _cached_levelset(cache, mesh, spacing, budget):
    """The mesh parts' level sets, from the cache when the same mesh and spacing were banded before
    (else built, after the memory check of ``budget``: see :func:`steps.build_levelset`)."""
    from ..mesh import SurfaceLevelSet

    key = hash_key("levelset", __version__, mesh.vertices, mesh.faces, mesh.unit, mesh.part_names,
                   mesh.part_of, spacing)
    found = cache.load("levelset", key)
    if found is not None:
        logger.info("level sets: from the cache")
        return SurfaceLevelSet.from_arrays(found)
    logger.info("building the level sets of %s", mesh.source or "the mesh")
    ls = steps.build_levelset(mesh, spacing=spacing, **budget)
    cache.store("levelset", key, ls.to_arrays())
    return ls
