"""The documentation's tables of named options are the registries' own (one source of truth)."""
from pathlib import Path

import pytest

from cortexflow.flows import CONSTRAINTS, FLOWS, INTEGRATORS
from cortexflow.io.export import EXPORT_FORMATS
from cortexflow.mesh.smoothing import VALUE_LAYOUTS
from cortexflow.pipeline.backends import BACKENDS
from cortexflow.pipeline.config import SCHEMA
from cortexflow.sensors.interpolation import METHODS
from cortexflow.sensors.signals import LAYOUTS
from cortexflow.synthetic.eeg import HEAD_MODELS
from cortexflow.utils import LENGTH_UNITS, VOLTAGE_UNITS

DOCS = Path(__file__).resolve().parents[1] / "docs"
REGISTRIES = [FLOWS, CONSTRAINTS, INTEGRATORS, METHODS, BACKENDS, LENGTH_UNITS, VOLTAGE_UNITS, LAYOUTS, HEAD_MODELS,
              EXPORT_FORMATS, VALUE_LAYOUTS]


@pytest.mark.parametrize("registry", REGISTRIES, ids=lambda r: r.concept)
def test_docs_table_is_the_registry(registry):
    assert registry.markdown() in (DOCS / "cli.md").read_text(encoding="utf-8")


@pytest.mark.parametrize("section, key, registry", [("regularize", "flow", FLOWS),
                                                    ("regularize", "constraint", CONSTRAINTS),
                                                    ("interpolate", "method", METHODS),
                                                    ("run", "backend", BACKENDS), ("mesh", "unit", LENGTH_UNITS),
                                                    ("signals", "unit", VOLTAGE_UNITS),
                                                    ("signals", "layout", LAYOUTS), ("synthetic", "model", HEAD_MODELS),
                                                    ("values", "layout", VALUE_LAYOUTS)])
def test_pipeline_schema_choices_are_the_registry(section, key, registry):
    assert SCHEMA[section][key].choices == registry.names


def test_command_line_choices_are_the_registries():
    from cortexflow.app.cli import build_parser

    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices  # argparse keeps no public handle on subcommands
    options = {a.dest: a.choices for a in sub["map"]._actions if a.choices}
    assert options["flow"] == FLOWS.names and options["constraint"] == CONSTRAINTS.names
    assert options["method"] == METHODS.names and options["backend"] == BACKENDS.names
    assert options["unit"] == LENGTH_UNITS.names and options["layout"] == LAYOUTS.names
    assert {a.dest: a.choices for a in sub["export"]._actions if a.choices}["format"] == EXPORT_FORMATS.names
