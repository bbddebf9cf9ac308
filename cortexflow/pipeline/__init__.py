"""Composable pipelines: steps, TOML configuration, caching and resume, execution backends.

Each step of :mod:`cortexflow.pipeline.steps` is usable alone; :func:`run_pipeline`
composes them as a configuration (usually a TOML file, :func:`load_config`) says.
"""
from .backends import BACKENDS, run_frames
from .cache import Cache, hash_key
from .config import SCHEMA, ConfigError, load_config, validate_config
from .runner import RunResult, run_key, run_pipeline
from .steps import (ComputedMap, OutputFile, Regularizer, StoredMap, build_levelset, load_mesh, load_montage,
                    load_signals, load_values, render, sensor_operator, write_maps)

__all__ = [
    "BACKENDS", "run_frames", "Cache", "hash_key", "SCHEMA", "ConfigError", "load_config", "validate_config",
    "RunResult", "run_key", "run_pipeline", "ComputedMap", "OutputFile", "Regularizer", "StoredMap",
    "build_levelset", "load_mesh", "load_montage", "load_signals", "load_values", "render", "sensor_operator",
    "write_maps",
]
