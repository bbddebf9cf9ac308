"""Cortex meshes: reading, checks and repair, narrow-band level sets, and data transfer
between mesh vertices and the band."""
from .checks import MeshError, MeshReport, check_mesh, check_units, inspect_mesh, repair_mesh
from .io import Mesh, convert_length, read_mesh, read_vertex_values, write_mesh
from .levelset import FoldReport, MeshLevelSet, default_spacing, fold_report, mesh_level_set, vertex_normals

__all__ = ["MeshError", "MeshReport", "check_mesh", "check_units", "inspect_mesh", "repair_mesh",
           "Mesh", "convert_length", "read_mesh", "read_vertex_values", "write_mesh",
           "FoldReport", "MeshLevelSet", "default_spacing", "fold_report", "mesh_level_set", "vertex_normals"]
