"""Reading and writing cortexflow files (HDF5; layout in ``docs/hdf5-format.md``)."""
from .export import EXPORT_FORMATS, export_map, hemispheres, to_source_estimate
from .hdf5 import (
    FORMAT,
    FORMAT_VERSION,
    FormatError,
    MapData,
    OutputExistsError,
    PartialMismatchError,
    Result,
    Writer,
    describe,
    frame_rms,
    map_chunks,
    partial_path,
    read,
    sha256,
)
from .safety import OutputBusyError, StorageError

__all__ = [
    "EXPORT_FORMATS",
    "export_map",
    "hemispheres",
    "to_source_estimate",
    "FORMAT",
    "FORMAT_VERSION",
    "FormatError",
    "MapData",
    "OutputExistsError",
    "OutputBusyError",
    "PartialMismatchError",
    "StorageError",
    "Result",
    "Writer",
    "describe",
    "frame_rms",
    "map_chunks",
    "partial_path",
    "read",
    "sha256",
]
