"""The package's layout: lazy front door, deprecated paths, layers that import only downwards."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "cortexflow"


def test_importing_the_io_layer_does_not_load_numba():
    code = "import sys, cortexflow.io; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("old, name, new", [("cortexflow.manifold", "BandedManifold", "cortexflow.core"),
                                            ("cortexflow.grid", "Band", "cortexflow.core.grid"),
                                            ("cortexflow.graph", "GraphDomain", "cortexflow.core.graph"),
                                            ("cortexflow.cli", "main", "cortexflow.app.cli"),
                                            ("cortexflow.bench", "main", "cortexflow.app.bench")])
def test_moved_modules_still_import_with_a_deprecation_warning(old, name, new):
    import importlib

    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=f"{old} moved to {new}"):
        value = getattr(module, name)
    assert value is getattr(importlib.import_module(new), name)


# which layers each may import (relative imports inside cortexflow)
LAYERS = {
    "kernels": set(),
    "utils": set(),
    "core": {"kernels", "utils"},
    "flows": {"core", "kernels", "utils"},
    "io": {"utils"},
    "mesh": {"core", "flows", "kernels", "utils"},
    "sensors": {"core", "mesh", "utils"},
    "synthetic": {"sensors", "utils"},
    "pipeline": {"core", "flows", "io", "mesh", "sensors", "synthetic", "utils", "viz"},
    "viz": {"io", "utils"},
    "app": {"core", "flows", "io", "mesh", "pipeline", "sensors", "synthetic", "utils", "viz"},
}


def _imported_layers(path: Path, layer: str):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            parts = path.relative_to(PACKAGE).parts[:-1]
            base = list(parts[: len(parts) - (node.level - 1)]) if node.level > 1 else list(parts)
            target = (base + (node.module.split(".") if node.module else []))
            if target and target[0] != layer and not target[0].startswith("_"):
                yield target[0], node.lineno


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_layers_import_only_downwards(layer):
    bad = []
    for path in sorted((PACKAGE / layer).rglob("*.py")):
        for target, line in _imported_layers(path, layer):
            if target not in LAYERS[layer]:
                bad.append(f"{path.relative_to(PACKAGE)}:{line} imports {target}")
    assert not bad, bad
