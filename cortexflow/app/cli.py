"""The ``cortexflow`` command.

Exit codes (stable, for scripts):

====  ==========================================================================
0     success (also: the output is already up to date)
1     internal error (a bug: please report it with the traceback, ``--debug``)
2     bad input: usage, configuration, input files or parameters
3     the output exists and ``--overwrite`` was not given
130   interrupted (Ctrl-C); ``cortexflow run`` resumes from the partial file
====  ==========================================================================
"""
from __future__ import annotations

import argparse
import math
import sys
import traceback
from pathlib import Path

from ..flows.constraints import CONSTRAINTS
from ..flows.integrators import DEFAULT_MAX_STAGES, INTEGRATORS
from ..flows.models import FLOWS
from ..io.export import EXPORT_FORMATS
from ..io.hdf5 import DTYPES
from ..flows.stepping import MAX_STEPS
from ..mesh.recording import COUPLINGS
from ..mesh.smoothing import VALUE_LAYOUTS
from ..pipeline.backends import BACKENDS
from ..pipeline.config import SCHEDULER_ENV
from ..sensors.interpolation import EEG_MAP_MEANING, METHODS
from ..sensors.signals import LAYOUTS
from ..utils import LENGTH_UNITS, VOLTAGE_UNITS, use_log_level, warnings_to_log
from ..utils.budget import parse_bytes

__all__ = ["main", "EXIT_OK", "EXIT_INTERNAL", "EXIT_BAD_INPUT", "EXIT_EXISTS", "EXIT_INTERRUPTED"]

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_EXISTS, EXIT_INTERRUPTED = 0, 1, 2, 3, 130



def _number(kind, minimum=None, exclusive=True, maximum=None):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if minimum is not None and (value <= minimum if exclusive else value < minimum):
            raise argparse.ArgumentTypeError(f"expected a number {'>' if exclusive else '>='} {minimum}, got {text}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"expected a number <= {maximum}, got {text}")
        return value
    return parse


def _frames(text):
    """``--frames``: ``5``, ``1,3,8`` or a slice ``0:100`` / ``0:100:10`` (Python's, end excluded)."""
    try:
        if ":" in text:
            return slice(*[int(x) if x.strip() else None for x in text.split(":")])
        return [int(x) for x in text.split(",") if x.strip()]
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected frames as 5, 1,3,8 or start:stop[:step], got {text!r}") from None


def _add_debug(p):
    # also after the subcommand; SUPPRESS keeps the top-level value when it is not repeated here
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")


def _size(text):
    try:
        parse_bytes(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def _add_execution(p):
    g = p.add_argument_group("execution")
    g.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    g.add_argument("--backend", choices=BACKENDS.names, help="where frames run (default: serial): " + BACKENDS.help())
    g.add_argument("--workers", type=_number(int, 0), help="worker processes (default: one per core)")
    g.add_argument("--scheduler", metavar="ADDRESS", help="a running Dask scheduler, e.g. tls://10.0.0.5:8786 "
                                                          "(implies --backend dask; default: $" + SCHEDULER_ENV +
                                                          ", else a local cluster); see docs/user-guide.md before "
                                                          "connecting to a cluster that is not your own")
    g.add_argument("--no-report", action="store_true", help="skip the HTML report and the PNG figures")
    g.add_argument("--dtype", choices=DTYPES, help="storage type of the maps (default float64; float32 halves "
                                                   "the file)")
    g.add_argument("--max-memory", metavar="SIZE", type=_size, help="refuse a run whose estimated memory exceeds "
                                                                    "this, e.g. 16GB (default: the memory available; a "
                                                                    "linear flow's operator runs its columns in groups "
                                                                    "that fit)")
    g.add_argument("--max-steps", metavar="N", type=_number(int, 0), help="refuse a flow that needs more time "
                                                                          f"steps than this (default {MAX_STEPS})")
    g.add_argument("--quiet", "-q", action="store_true", help="no progress bars, print only errors")


def _add_flow(p):
    g = p.add_argument_group("regularization")
    g.add_argument("--flow", required=True, choices=FLOWS.names, help=FLOWS.help())
    when = g.add_mutually_exclusive_group(required=True)
    when.add_argument("--time", type=_number(float, 0.0), help="diffusion time in (mesh unit)^2, e.g. 4 for "
                                                                "4 mm^2 on a cortex in mm")
    when.add_argument("--fwhm", type=_number(float, 0.0), help="heat flow only: width of the equivalent "
                                                                "Gaussian kernel in mesh units")
    g.add_argument("--beta", type=_number(float, 0.0), help="Beltrami beta (default 1)")
    g.add_argument("--p", type=_number(float, 1.0, exclusive=False, maximum=2.0),
                   help="p-harmonic exponent in [1, 2] (default 1.5)")
    g.add_argument("--epsilon", type=_number(float, 0.0), help="TV / p-harmonic regularization of |grad u|")
    g.add_argument("--scheme", choices=INTEGRATORS.names,
                   help="time integrator (default: the flow's): " + INTEGRATORS.help())
    g.add_argument("--constraint", choices=CONSTRAINTS.names, default="none",
                   help="constraint on the values (default none): " + CONSTRAINTS.help())
    g.add_argument("--tolerance", type=_number(float, 0.0), help="choose the flow's steps for this time-integration "
                                                                 "error, relative to the largest value, e.g. 1e-3 "
                                                                 "(default: fixed steps)")
    g.add_argument("--max-stages", type=_number(int, 2, exclusive=False),
                   help=f"most RKL2 stages per step when the steps are chosen automatically "
                        f"(default {DEFAULT_MAX_STAGES}; more: fewer, longer steps, whose time error grows like the "
                        "step squared)")
    g.add_argument("--spacing", type=_number(float, 0.0), help="grid spacing in mesh units "
                                                                "(default: chosen from the mesh)")
    g.add_argument("--unit", default="mm", choices=LENGTH_UNITS.names, help="length unit of the mesh (default mm)")
    g.add_argument("--mask", nargs="+", metavar="FILE",
                   help="the region the flows run on (values outside are kept; nothing diffuses across its "
                        "border): a FreeSurfer .label or .annot (FILE.annot:name,name), a GIFTI label file, a "
                        "0/1 per-vertex array, one file per hemisphere, or fsaverage5:cortex (no medial wall)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``cortexflow`` command (its choices come from the registries)."""
    parser = argparse.ArgumentParser(
        prog="cortexflow",
        description="Intrinsic regularization of EEG and cortical maps on level-set surfaces "
                    "(Beltrami, TV, p-harmonic and heat flows).",
        epilog="Exit codes: 0 success, 1 internal error, 2 bad input, 3 output exists (use --overwrite), "
               "130 interrupted (re-run to resume). See docs/cli.md.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="run pipelines described by TOML files",
                       description="Run pipeline TOML files (see docs/user-guide.md), one after another (e.g. one per "
                                   "subject); all are checked before the first starts. A finished output with the "
                                   "same configuration is left as it is; an interrupted run is resumed.")
    p.add_argument("pipeline", metavar="PIPELINE.toml", nargs="+")
    p.add_argument("--out", metavar="DIR", help="write the outputs (each under its own name, with its report, "
                                                "figures and cache) into DIR; without it a pipeline writes only "
                                                "under its own directory")
    _add_execution(p)

    p = sub.add_parser("smooth", help="regularize per-vertex data on a mesh",
                       description="Regularize per-vertex data (a (V,), (V, m) or (T, V, m) array) on a closed "
                                   "mesh and write HDF5 (/maps/input, /maps/regularized).",
                       epilog="example: cortexflow smooth lh.pial --values lh.thickness --out thick.h5 "
                              "--flow beltrami --beta 1 --time 4")
    p.add_argument("mesh", metavar="MESH", nargs="+",
                   help="mesh file (.gii, FreeSurfer, .ply, .obj, .off, .stl), two hemisphere files, or "
                        "fsaverage5:pial (both hemispheres), fsaverage5:pial_left")
    p.add_argument("--values", required=True, metavar="FILE",
                   help="per-vertex data (.npy, .csv, .gii, FreeSurfer morphometry) or fsaverage5:thickness_left")
    p.add_argument("--values-unit", default="", metavar="UNIT", help="unit of the values, e.g. mm (recorded)")
    p.add_argument("--values-layout", choices=VALUE_LAYOUTS.names,
                   help="axes of a 2-D values array whose shape does not say them ((V, k) or (V, V)): "
                        + VALUE_LAYOUTS.help())
    p.add_argument("--out", required=True, metavar="OUT.h5")
    _add_flow(p)
    _add_execution(p)

    p = sub.add_parser("map", help="EEG sensors -> cortex -> regularize -> HDF5, in one go",
                       description="Interpolate EEG signals onto a surface and regularize every frame. "
                                   + EEG_MAP_MEANING,
                       epilog="example: cortexflow map fsaverage5:pial_left --montage fsaverage_1005 "
                              "--signals eeg.fif --out eeg.h5 --flow beltrami --beta 1 --time 4")
    p.add_argument("mesh", metavar="MESH", nargs="+",
                   help="mesh file, two hemisphere files (lh.pial rh.pial), or fsaverage5:pial (both hemispheres)")
    p.add_argument("--montage", help="MNE montage name (in the mesh's frame), electrodes file, or a recording with "
                                     "digitized positions (FIF); default: the --signals file's own digitization")
    p.add_argument("--trans", metavar="FILE", help="head -> MRI transform of the montage: MNE -trans.fif or a 4x4 "
                                                   "text file (metres)")
    p.add_argument("--scalp", metavar="FILE", help="head surface for the coregistration check (-head.fif or a "
                                                   "mesh); fsaverage5 meshes use MNE's fsaverage head")
    p.add_argument("--montage-unit", choices=LENGTH_UNITS.names, help="unit of a montage table")
    p.add_argument("--signals", required=True, metavar="FILE", help="NPY/CSV/HDF5 or any file MNE reads")
    p.add_argument("--layout", choices=LAYOUTS.names, help="orientation of an array file")
    p.add_argument("--sfreq", type=_number(float, 0.0), help="sampling rate of an array file, Hz")
    p.add_argument("--signal-unit", choices=VOLTAGE_UNITS.names, help="unit of an array file")
    p.add_argument("--channels", help="comma-separated channel names of an array file")
    p.add_argument("--tmin", type=_number(float), help="start of the time window, s")
    p.add_argument("--tmax", type=_number(float), help="end of the time window, s")
    p.add_argument("--average-reference", action="store_true")
    p.add_argument("--method", default="spline", choices=METHODS.names,
                   help="sensor interpolation (default spline): " + METHODS.help())
    p.add_argument("--coupling", choices=COUPLINGS.names, default="joint",
                   help="how frames are regularized (default joint): " + COUPLINGS.help())
    p.add_argument("--rank-tolerance", type=_number(float, 0.0, exclusive=False, maximum=1.0),
                   help="joint coupling: drop the signals' singular values below this fraction of the largest "
                        "(default 0: keep the numerical rank); a linear flow (heat) given one runs on the subspace's "
                        "columns instead of the operator's")
    p.add_argument("--out", required=True, metavar="OUT.h5")
    _add_flow(p)
    _add_execution(p)

    p = sub.add_parser("inspect", help="describe a cortexflow HDF5 file in words")
    p.add_argument("file", metavar="FILE.h5")

    p = sub.add_parser("export", help="write a map in another tool's format (GIFTI, MGH, CIFTI, MNE, NumPy)",
                       description="Write one map of a cortexflow file as " + EXPORT_FORMATS.help()
                                   + ". Frames are written block by block (see docs/ecosystem.md).",
                       epilog="example: cortexflow export eeg.h5 --map regularized --format cifti --out eeg")
    p.add_argument("file", metavar="FILE.h5")
    p.add_argument("--map", help="the map (default: regularized, else the first)")
    p.add_argument("--format", required=True, choices=EXPORT_FORMATS.names, help=EXPORT_FORMATS.help())
    p.add_argument("--out", metavar="PATH", help="output stem (default FILE_MAP beside the file); a suffix of "
                                                 "the format is kept (x.mgz: compressed, x-stc.h5: MNE's HDF5)")
    p.add_argument("--frames", type=_frames, help="frames to write: 5, 1,3,8 or start:stop[:step] (default all)")
    p.add_argument("--hemi", choices=("lh", "rh"), help="hemisphere of a one-part surface whose name does not "
                                                         "say it (cifti, stc)")
    p.add_argument("--quiet", "-q", action="store_true", help="print only errors")

    p = sub.add_parser("view", help="an interactive HTML view of a map (both hemispheres, frames, electrodes)",
                       description="Write a self-contained HTML page (plotly, works offline) showing a map of a "
                                   "cortexflow file on its surface: a frame slider, the electrodes, the colour bar "
                                   "in the map's unit and the RMS time course.",
                       epilog="example: cortexflow view eeg.h5 --map interpolated --frames 0:200:10")
    p.add_argument("file", metavar="FILE.h5")
    p.add_argument("--map", help="the map (default: regularized, else the first)")
    p.add_argument("--out", metavar="PAGE.html", help="default: FILE_MAP_view.html beside the file")
    p.add_argument("--frames", type=_frames, help="frames of the slider: 5, 1,3,8 or start:stop[:step] "
                                                  "(default: up to 60 evenly spaced)")
    p.add_argument("--quiet", "-q", action="store_true", help="print only errors")

    sub.add_parser("bench", help="run the benchmarks (arguments are passed on; see cortexflow bench --help)",
                   add_help=False)

    p = sub.add_parser("demo", help="fsaverage5 cortex + MNE montage + synthetic EEG -> Beltrami -> HDF5, "
                                    "figures, report")
    p.add_argument("--out", default="cortexflow-demo", metavar="DIR", help="output directory (default "
                                                                             "./cortexflow-demo)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", "-q", action="store_true")
    for name, command in sub.choices.items():
        if name != "bench":
            _add_debug(command)
    return parser


def _execution(args, run):
    """Apply the execution options of the command line to a ``[run]`` table."""
    if args.overwrite:
        run["overwrite"] = True
    if args.backend:
        run["backend"] = args.backend
    elif args.scheduler:
        run["backend"] = "dask"
    if args.workers:
        run["workers"] = args.workers
    if args.no_report:
        run["report"] = run["figures"] = False
    if args.dtype:
        run["dtype"] = args.dtype
    if args.max_memory:
        run["max_memory"] = args.max_memory
    if args.max_steps:
        run["max_steps"] = args.max_steps
    return run


def _regularize_section(args):
    reg = {"flow": args.flow, "constraint": args.constraint}
    # only what was given: a setting the flow ignores is an error
    for key in ("time", "fwhm", "beta", "p", "epsilon", "tolerance", "scheme", "max_stages"):
        if getattr(args, key) is not None:
            reg[key] = getattr(args, key)
    return reg


def _common(args):
    raw = {"run": _execution(args, {"output": str(Path(args.out).absolute())}),
           "mesh": {"path": [_abs(m) for m in args.mesh] if len(args.mesh) > 1 else _abs(args.mesh[0]),
                    "unit": args.unit},
           "regularize": _regularize_section(args)}
    if args.spacing:
        raw["levelset"] = {"spacing": args.spacing}
    if args.mask:
        raw["mask"] = {"path": [_abs(m) for m in args.mask] if len(args.mask) > 1 else _abs(args.mask[0])}
    return raw


def _abs(path):
    return path if path.startswith("fsaverage5:") else str(Path(path).absolute())


def _smooth_config(args):
    raw = _common(args)
    raw["values"] = {"path": _abs(args.values), "unit": args.values_unit}
    if args.values_layout:
        raw["values"]["layout"] = args.values_layout
    return raw


def _map_config(args):
    raw = _common(args)
    montage = args.montage or ""
    raw["sensors"] = {"montage": montage if not Path(montage).suffix else _abs(montage)}
    for key in ("trans", "scalp"):
        if getattr(args, key):
            raw["sensors"][key] = _abs(getattr(args, key))
    if args.montage_unit:
        raw["sensors"]["unit"] = args.montage_unit
    sig = {"path": _abs(args.signals), "average_reference": args.average_reference}
    for key, value in (("layout", args.layout), ("sfreq", args.sfreq), ("unit", args.signal_unit),
                       ("tmin", args.tmin), ("tmax", args.tmax)):
        if value is not None:
            sig[key] = value
    if args.channels:
        sig["channels"] = [c.strip() for c in args.channels.split(",") if c.strip()]
    raw["signals"] = sig
    raw["interpolate"] = {"method": args.method}
    raw["regularize"]["coupling"] = args.coupling
    if args.rank_tolerance is not None:
        raw["regularize"]["rank_tolerance"] = args.rank_tolerance
    return raw


def _say(quiet, *lines):
    if not quiet:
        for line in lines:
            print(line)


def _run_config(raw_or_path, args, source):
    """Run one configuration (a dict, or a TOML path) with the command-line overrides; print a summary."""
    from ..pipeline import load_config, run_pipeline, validate_config

    if isinstance(raw_or_path, dict):
        cfg = validate_config(raw_or_path, source=source)
    else:
        cfg = load_config(raw_or_path, out_dir=args.out)
        _execution(args, cfg["run"])
    result = run_pipeline(cfg, quiet=args.quiet, source=source, scheduler=args.scheduler)
    if result.status == "up to date":
        _say(args.quiet, f"{result.output}: up to date (same configuration and inputs); nothing to do")
        return EXIT_OK
    resumed = f", {result.frames - result.frames_computed} kept from the interrupted run" \
        if result.status == "resumed" else ""
    _say(args.quiet, f"wrote {result.output} ({result.frames} frames{resumed})",
         *([f"report: {result.report}"] if result.report else []),
         *[f"warning: {w}" for w in result.warnings])
    return EXIT_OK


def _bad_input_types():
    from ..flows import SolverError, ToleranceError
    from ..io import FormatError, PartialMismatchError
    from ..pipeline import ConfigError

    # OSError: every failure of the operating system (no space, read-only, size limit, permission, a
    # vanished directory) is one line naming the path and the cause
    # SolverError, ToleranceError: steps that the parameters make unreachable (they name the flow, the step
    # and the residual or error estimate)
    return (ConfigError, FormatError, PartialMismatchError, ValueError, OSError, KeyError, SolverError,
            ToleranceError)


def _one_line(exc) -> str:
    """The message of a bad-input error, on one line."""
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    if isinstance(exc, OSError) and type(exc).__str__ is OSError.__str__ and exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _dispatch(args) -> int:
    if args.command == "run":
        from ..pipeline import load_config

        for path in args.pipeline:  # every file is checked before any work starts
            load_config(path, out_dir=args.out)
        for path in args.pipeline:
            _run_config(Path(path), args, path)
        return EXIT_OK
    if args.command == "smooth":
        return _run_config(_smooth_config(args), args, "cortexflow smooth")
    if args.command == "map":
        return _run_config(_map_config(args), args, "cortexflow map")
    if args.command == "inspect":
        from ..io import describe

        print(describe(args.file))
        return EXIT_OK
    if args.command == "export":
        from ..io.export import export_map

        for path in export_map(args.file, args.map, args.format, args.out, frames=args.frames, hemi=args.hemi):
            _say(args.quiet, f"wrote {path}")
        return EXIT_OK
    if args.command == "view":
        from ..viz.viewer import write_viewer

        _say(args.quiet, f"wrote {write_viewer(args.file, args.map, args.out, frames=args.frames)}")
        return EXIT_OK
    if args.command == "demo":
        from .demo import run_demo

        run_demo(args.out, overwrite=args.overwrite, quiet=args.quiet)
        return EXIT_OK
    return EXIT_BAD_INPUT


def main(argv=None) -> int:
    """Run the ``cortexflow`` command; returns its exit code (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        from .bench import main as bench_main

        return int(bench_main(argv[1:]) or 0)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    # messages and progress at INFO; --quiet: errors only (warnings too go through the logger)
    try:
        with use_log_level("ERROR" if getattr(args, "quiet", False) else "INFO"), warnings_to_log():
            return _dispatch(args)
    except FileExistsError as exc:  # the output exists, or another run is writing it
        print(f"cortexflow: error: {exc}", file=sys.stderr)
        return EXIT_EXISTS
    except KeyboardInterrupt:
        print("cortexflow: interrupted; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    except _bad_input_types() as exc:
        if args.debug:
            traceback.print_exc()
        print(f"cortexflow: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception:  # a bug, not bad input
        traceback.print_exc()
        print("cortexflow: internal error (the traceback above); please report it", file=sys.stderr)
        return EXIT_INTERNAL
