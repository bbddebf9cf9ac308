"""Pipeline configuration: a TOML file, validated against one schema.

The file is parsed with the standard library (``tomllib``) and never executes
code: flows, constraints, backends and interpolation methods are chosen by name
from fixed lists. Every error names the file, the key and what was expected.
Relative paths are resolved against the TOML file's directory.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..flows.constraints import CONSTRAINTS
from ..flows.integrators import DEFAULT_MAX_STAGES, INTEGRATORS
from ..flows.models import FLOWS
from ..flows.stepping import MAX_STEPS
from ..io.hdf5 import DTYPES
from ..mesh.recording import COUPLINGS
from ..mesh.smoothing import VALUE_LAYOUTS
from ..sensors.interpolation import METHODS
from ..sensors.signals import LAYOUTS
from ..synthetic.eeg import HEAD_MODELS
from ..utils import LENGTH_UNITS, VOLTAGE_UNITS
from ..utils.check import suggest
from .backends import BACKENDS

#: environment variable naming the Dask scheduler (the operator's choice, never a pipeline file's)
SCHEDULER_ENV = "CORTEXFLOW_DASK_SCHEDULER"

__all__ = ["ConfigError", "SCHEMA", "load_config", "validate_config"]


class ConfigError(ValueError):
    """A pipeline configuration is invalid; the message names the file and the key."""


@dataclass(frozen=True)
class Key:
    """One configuration key: its type, default, and constraints."""

    kind: type | tuple
    default: object = None
    required: bool = False
    choices: tuple | None = None
    minimum: float | None = None
    exclusive_minimum: bool = False
    maximum: float | None = None
    path: bool = False
    help: str = ""

    def expected(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        kinds = self.kind if isinstance(self.kind, tuple) else (self.kind,)
        names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", list: "a list"}
        if set(kinds) == {int, float}:
            kinds = (float,)
        text = " or ".join(names.get(k, k.__name__) for k in kinds)
        if self.minimum is not None:
            text += f" {'>' if self.exclusive_minimum else '>='} {self.minimum}"
        if self.maximum is not None:
            text += f" and <= {self.maximum}"
        return text


_NUM = (int, float)

SCHEMA = {
    "run": {
        "output": Key(str, required=True, path=True, help="the HDF5 file to write"),
        "overwrite": Key(bool, False, help="replace an existing output"),
        "backend": Key(str, "serial", choices=BACKENDS.names),
        "workers": Key(int, 0, minimum=0, help="0: one per core (processes and dask backends)"),
        "cache": Key(bool, True, help="reuse finished steps from <output>.cache/"),
        "report": Key(bool, True, help="write <output>.html with figures"),
        "figures": Key(bool, True, help="write PNG figures next to the output"),
        "dtype": Key(str, "float64", choices=DTYPES, help="storage type of the maps (float32 halves the file)"),
        "compress": Key(bool, False, help="gzip the maps (EEG maps shrink little; publishing takes longer)"),
        "max_memory": Key(str, "", help="refuse a run whose estimated memory exceeds this (e.g. \"8 GB\"; a linear "
                                        "flow's operator runs its columns in groups that fit); empty: the memory "
                                        "available now"),
        "max_steps": Key(int, MAX_STEPS, minimum=1, help="refuse a flow that needs more time steps than this"),
    },
    "mesh": {
        "path": Key((str, list), required=True, path=True,
                    help="mesh file, a list of files (the parts, e.g. two hemispheres), or "
                         "fsaverage5:<surface>[_<hemi>] (e.g. fsaverage5:pial: both hemispheres)"),
        "unit": Key(str, "mm", choices=LENGTH_UNITS.names),
    },
    "levelset": {
        "spacing": Key(_NUM, 0.0, minimum=0.0, help="grid spacing in mesh units; 0: chosen from the mesh"),
    },
    "values": {
        "path": Key(str, required=True, path=True,
                    help="per-vertex data (NPY, CSV, GIFTI, FreeSurfer morphometry) or fsaverage5:<map>_<hemi>"),
        "unit": Key(str, ""),
        "name": Key(str, "input", help="name of the map in the output"),
        "layout": Key(str, None, choices=VALUE_LAYOUTS.names,
                      help="axes of a 2-D array whose shape does not say it ((V, k) or (V, V))"),
    },
    "mask": {
        "path": Key((str, list), required=True, path=True,
                    help="the region the flows run on (values outside are kept): a FreeSurfer .label or .annot "
                         "(FILE.annot:name,name), a GIFTI label file, a per-vertex 0/1 array, one file per part, "
                         "or fsaverage5:cortex[_<hemi>] (fsaverage5 without the medial wall)"),
    },
    "sensors": {
        "montage": Key(str, "", help="an MNE montage name (e.g. fsaverage_1005), an electrodes file, or a "
                                                "recording with digitized positions (FIF); empty: the [signals] "
                                                "file's own digitization"),
        "trans": Key(str, "", path=True, help="head -> MRI transform of the montage: an MNE -trans.fif or a 4x4 "
                                              "text file (metres)"),
        "scalp": Key(str, "", path=True, help="the head surface the sensors sit on, for the coregistration check "
                                              "(-head.fif, or a mesh in the mesh's unit); fsaverage5 meshes use "
                                              "MNE's fsaverage head"),
        "unit": Key(str, None, choices=LENGTH_UNITS.names, help="unit of the positions in a montage table"),
        "bads": Key(list, [], help="channels to exclude"),
        "channels": Key((list, str), [], help="channels to keep: a list of names, or an MNE montage name "
                                              "whose channel names to keep (e.g. biosemi64)"),
    },
    "signals": {
        "path": Key(str, required=True, path=True, help="signals file (NPY, CSV, HDF5 or any MNE-readable file)"),
        "layout": Key(str, None, choices=LAYOUTS.names, help="orientation of an array file"),
        "sfreq": Key(_NUM, None, minimum=0.0, exclusive_minimum=True, help="sampling rate of an array file, Hz"),
        "unit": Key(str, None, choices=VOLTAGE_UNITS.names, help="unit of an array file"),
        "channels": Key(list, [], help="channel names of the rows/columns of an array file"),
        "tmin": Key(_NUM, None, help="start of the time window, s"),
        "tmax": Key(_NUM, None, help="end of the time window, s"),
        "average_reference": Key(bool, False),
    },
    "synthetic": {
        "dipoles": Key(int, 3, minimum=1, help="number of dipoles on fsaverage5's pial surface"),
        "frames": Key(int, 20, minimum=1),
        "sfreq": Key(_NUM, 250.0, minimum=0.0, exclusive_minimum=True),
        "noise": Key(_NUM, 0.5, minimum=0.0, help="sensor noise standard deviation, microvolts"),
        "seed": Key(int, 0),
        "model": Key(str, "mne-sphere", choices=HEAD_MODELS.names,
                     help="forward model: MNE's four-shell sphere (skull smoothing) or a homogeneous sphere"),
    },
    "interpolate": {
        "method": Key(str, "spline", choices=METHODS.names),
    },
    "regularize": {
        "flow": Key(str, required=True, choices=FLOWS.names),
        "time": Key(_NUM, None, minimum=0.0, exclusive_minimum=True, help="diffusion time in (mesh unit)^2"),
        "fwhm": Key(_NUM, None, minimum=0.0, exclusive_minimum=True, help="heat flow only: FWHM in mesh units"),
        "beta": Key(_NUM, 1.0, minimum=0.0, exclusive_minimum=True),
        "p": Key(_NUM, 1.5, minimum=1.0, maximum=2.0, help="exponent of the p-harmonic flow"),
        "epsilon": Key(_NUM, None, minimum=0.0, exclusive_minimum=True),
        "scheme": Key(str, None, choices=INTEGRATORS.names,
                      help="time integrator (default: the flow's, semi-implicit for tv and pharmonic, else rkl2)"),
        "coupling": Key(str, None, choices=COUPLINGS.names,
                        help="joint: one metric for all frames of a recording (default for [sensors]); "
                             "frame: each frame its own (default for [values])"),
        "rank_tolerance": Key(_NUM, 0.0, minimum=0.0, maximum=1.0,
                              help="joint coupling: drop the signals' singular values below this fraction of "
                                   "the largest (0: keep the numerical rank); a linear flow given one runs on the "
                                   "subspace's columns instead of the operator's"),
        "constraint": Key(str, "none", choices=CONSTRAINTS.names, help="tangent: vectors tangent to the surface "
                                                                  "(3 channels); unit: unit vectors"),
        "tolerance": Key(_NUM, None, minimum=0.0, exclusive_minimum=True,
                         help="steps chosen for this time-integration error, relative to the largest value "
                              "(default: fixed steps)"),
        "max_stages": Key(int, DEFAULT_MAX_STAGES, minimum=2,
                          help="most RKL2 stages per step when the steps are chosen automatically (more: fewer, "
                               "longer steps, whose time error grows like the step squared)"),
        "name": Key(str, "regularized"),
    },
}


def _check_value(where, key, spec, value):
    kinds = spec.kind if isinstance(spec.kind, tuple) else (spec.kind,)
    ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
    if not ok:
        raise ConfigError(f"{where}.{key}: expected {spec.expected()}, got {value!r} ({type(value).__name__})")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}.{key}: expected a finite number, got {value!r}")
    if spec.choices and value not in spec.choices:
        raise ConfigError(f"{where}.{key}: expected {spec.expected()}, got {value!r}{suggest(value, spec.choices)}")
    if spec.minimum is not None and isinstance(value, _NUM):
        bad = value <= spec.minimum if spec.exclusive_minimum else value < spec.minimum
        if bad or (spec.maximum is not None and value > spec.maximum):
            raise ConfigError(f"{where}.{key}: expected {spec.expected()}, got {value!r}")


def _resolve(base, value):
    """A path relative to the configuration file's directory (built-in names stay as they are; an
    annotation's region names, ``FILE.annot:name,name``, stay after the resolved file)."""
    head, _, names = value.rpartition(":")
    if head and Path(head).suffix.lower() in (".annot", ".gii"):
        return f"{_resolve(base, head)}:{names}"
    return value if value.startswith("fsaverage5:") else str((Path(base) / value).resolve())


# settings that only some choices use: given for another, they would be ignored, so they are errors
_USED_BY = {"beta": ("flow", ("beltrami",)), "p": ("flow", ("pharmonic",)), "epsilon": ("flow", ("tv", "pharmonic"))}


def validate_config(raw: dict, *, source="configuration", base=None) -> dict:
    """Check a parsed configuration against :data:`SCHEMA`; return it with defaults filled in.

    Parameters
    ----------
    raw : dict
        As parsed from TOML.
    source : str
        Name used in error messages (the file name).
    base : Path, optional
        Directory against which relative paths are resolved.

    Raises
    ------
    ConfigError
    """
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a table of sections")
    out = {}
    for section, table in raw.items():
        if section not in SCHEMA:
            raise ConfigError(f"{source}: unknown section [{section}]{suggest(section, SCHEMA)}; "
                              f"known sections: {', '.join(SCHEMA)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section}] must be a table, got {table!r}")
        for key in table:
            if section == "run" and key == "scheduler":
                raise ConfigError(f"{source}: [run] scheduler: a pipeline file cannot name a Dask scheduler "
                                  f"(connecting hands the run, and the results it unpickles, to that cluster); "
                                  f"the operator gives it on the command line (--scheduler ADDRESS) or in the "
                                  f"environment ({SCHEDULER_ENV})")
            if key not in SCHEMA[section]:
                raise ConfigError(f"{source}: [{section}] has unknown key {key!r}{suggest(key, SCHEMA[section])}; "
                                  f"known keys: {', '.join(SCHEMA[section])}")
    for section in ("run", "mesh", "regularize"):
        if section not in raw:
            raise ConfigError(f"{source}: missing section [{section}]")
    inputs = [s for s in ("values", "sensors") if s in raw]
    if len(inputs) != 1:
        raise ConfigError(f"{source}: expected exactly one input, [values] (per-vertex data) or "
                          f"[sensors] (EEG), got {inputs or 'neither'}")
    if "sensors" in raw and not ({"signals", "synthetic"} & set(raw)):
        raise ConfigError(f"{source}: [sensors] needs [signals] (a recording) or [synthetic] (simulated EEG)")
    if "synthetic" in raw and not raw.get("sensors", {}).get("montage"):
        raise ConfigError(f"{source}: sensors.montage: missing; simulated EEG needs a montage (e.g. fsaverage_1005)")
    if "signals" in raw and "synthetic" in raw:
        raise ConfigError(f"{source}: give either [signals] or [synthetic], not both")
    for section, table in raw.items():
        where = f"{source}: {section}"
        filled = {}
        for key, spec in SCHEMA[section].items():
            if key in table:
                _check_value(where, key, spec, table[key])
                value = table[key]
                if spec.path and value and base is not None:
                    value = [_resolve(base, v) for v in value] if isinstance(value, list) else _resolve(base, value)
                filled[key] = value
            elif spec.required:
                raise ConfigError(f"{where}.{key}: missing; expected {spec.expected()}"
                                  + (f" ({spec.help})" if spec.help else ""))
            else:
                filled[key] = spec.default
        out[section] = filled
    for section in ("levelset", "interpolate"):
        out.setdefault(section, {k: s.default for k, s in SCHEMA[section].items()})
    reg = out["regularize"]
    if (reg["time"] is None) == (reg["fwhm"] is None):
        raise ConfigError(f"{source}: regularize: give exactly one of 'time' (diffusion time, mesh unit^2) "
                          f"or 'fwhm' (heat flow, mesh units)")
    if reg["fwhm"] is not None and reg["flow"] != "heat":
        raise ConfigError(f"{source}: regularize.fwhm: only meaningful for flow = 'heat', got flow = {reg['flow']!r}")
    for key, (by, users) in _USED_BY.items():
        if key in raw["regularize"] and reg[by] not in users:
            raise ConfigError(f"{source}: regularize.{key}: used only by {by} = {' or '.join(map(repr, users))}, "
                              f"got {by} = {reg[by]!r} (it would be ignored); remove it")
    if reg["coupling"] is None:
        reg["coupling"] = "joint" if "sensors" in out else "frame"
    elif reg["coupling"] == "joint" and "values" in out:
        raise ConfigError(f"{source}: regularize.coupling: 'joint' regularizes a recording in its sensor subspace "
                          "and needs [sensors]; per-vertex [values] run frame by frame (coupling = 'frame')")
    if "rank_tolerance" in raw["regularize"] and reg["coupling"] != "joint":
        raise ConfigError(f"{source}: regularize.rank_tolerance: used only by coupling = 'joint', got coupling = "
                          f"{reg['coupling']!r} (it would be ignored); remove it")
    if "max_memory" in raw["run"]:
        _check_size(f"{source}: run.max_memory", out["run"]["max_memory"])
    if reg["coupling"] == "joint" and reg["constraint"] != "none":
        raise ConfigError(f"{source}: regularize.constraint: a value constraint acts on every frame alone and "
                          "breaks the joint flow's equivalence in the sensor subspace; use coupling = 'frame' "
                          f"with constraint = {reg['constraint']!r}")
    return out


def _check_size(where, text):
    from ..utils.budget import parse_bytes

    try:
        parse_bytes(text)
    except ValueError as err:
        raise ConfigError(f"{where}: {err}") from None


def load_config(path, *, out_dir=None) -> dict:
    """Read and validate a pipeline TOML file.

    Parameters
    ----------
    path : path-like
    out_dir : path-like, optional
        Where the outputs go (the command line's ``--out DIR``): the output file keeps its
        name and moves into ``out_dir``, and its report, figures and cache with it. Without
        it, the output must lie under the pipeline file's directory.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML or does not match :data:`SCHEMA`, or if
        its output leaves the pipeline file's directory.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such pipeline file")
    try:
        with open(path, "rb") as handle:
            raw = tomllib.load(handle)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not valid TOML: the file is not UTF-8 text") from None
    config = validate_config(raw, source=str(path), base=path.parent)
    run = config["run"]
    output = Path(run["output"])
    if out_dir is not None:
        run["output"] = str(Path(out_dir).resolve() / output.name)
    elif not output.is_relative_to(path.parent.resolve()):
        raise ConfigError(f"{path}: run.output: {raw['run']['output']!r} is outside the pipeline file's directory "
                          f"{path.parent.resolve()}; a pipeline writes only beside itself unless the command line "
                          f"says where (cortexflow run {path.name} --out DIR)")
    return config
