"""Cortex meshes: reading, checks and repair, narrow-band level sets, data transfer between
mesh vertices and the band, and the smoothing of per-vertex data."""
from .checks import MeshError, MeshReport, check_mesh, check_units, components, inspect_mesh, repair_mesh, untangle
from .io import Mesh, convert_length, read_mesh, read_vertex_values, write_mesh
from .levelset import (FoldReport, MeshLevelSet, default_spacing, fold_report, mesh_level_set, surface_gaps,
                       vertex_normals)
from .masks import read_mask
from .parts import Part, SurfaceLevelSet, mesh_parts, surface_level_set
from .smoothing import VALUE_LAYOUTS, as_frames, flow_and_time, fwhm_to_time, regularize_vertices, smooth_vertex_values
from .transfer import band_to_vertices, vertex_to_band

__all__ = ["MeshError", "MeshReport", "check_mesh", "check_units", "components", "inspect_mesh", "repair_mesh",
           "untangle", "read_mask",
           "Part", "SurfaceLevelSet", "mesh_parts", "surface_level_set", "flow_and_time", "regularize_vertices",
           "Mesh", "convert_length", "read_mesh", "read_vertex_values", "write_mesh",
           "FoldReport", "MeshLevelSet", "default_spacing", "fold_report", "mesh_level_set", "surface_gaps",
           "vertex_normals",
           "as_frames", "fwhm_to_time", "smooth_vertex_values", "band_to_vertices", "vertex_to_band", "VALUE_LAYOUTS"]
