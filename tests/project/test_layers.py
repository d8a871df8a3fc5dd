"""The layers of the house, from the code's own imports (docs/ARCHITECTURE.md).

| layer      | may import                       |
|------------|----------------------------------|
| models     | nothing of ours                  |
| estimator  | models                           |
| twin       | models, estimator                |
| hardware   | models, estimator, twin          |
| lab        | everything                       |

Every ``import`` and ``from ... import`` in a layer's files counts, those inside functions
included (a lazy import is still a dependency). ``estimator`` and the maths of ``twin`` import
neither mujoco, serial nor rerun: checked by importing them in a fresh interpreter.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ORDER = ("models", "estimator", "twin", "hardware", "lab")
ALLOWED = {layer: set(ORDER[:i]) for i, layer in enumerate(ORDER)}
PURE = ["electrolocation.models.scene", "electrolocation.estimator.backend", "electrolocation.estimator.image",
        "electrolocation.estimator.survey", "electrolocation.estimator.particles",
        "electrolocation.estimator.controllers", "electrolocation.estimator.loop",
        "electrolocation.estimator.crb", "electrolocation.estimator.stopping",
        "electrolocation.estimator.recorder", "electrolocation.twin.field",
        "electrolocation.twin.electronics", "electrolocation.twin.model_backend",
        "electrolocation.twin.images"]


def imported_layers(path: Path, root: Path = ROOT) -> set[tuple[str, int]]:
    """(layer imported, line) for every import of ours in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:        # relative: resolve against the file's package
                pkg = path.relative_to(root).parent.parts
                base = list(pkg[:len(pkg) - node.level + 1])
                names = [".".join(["electrolocation", *base, *([node.module] if node.module else [])])]
            else:
                names = [node.module or ""]
        for name in names:
            parts = name.split(".")
            if parts[0] in ORDER:            # a bare top-level import of a layer: never (issue 13)
                out.add((f"bare {parts[0]}", node.lineno))
            elif parts[0] == "electrolocation" and len(parts) > 1 and parts[1] in ORDER:
                out.add((parts[1], node.lineno))
    return out


def layer_violations(root: Path = ROOT) -> list[str]:
    bad = []
    for layer in ORDER:
        for path in sorted((root / layer).rglob("*.py")):
            for used, line in sorted(imported_layers(path, root)):
                if used != layer and used not in ALLOWED[layer]:
                    bad.append(f"{path.relative_to(root)}:{line}: {layer} imports {used}")
    return bad


def test_no_import_runs_up_a_layer():
    assert layer_violations() == []


def test_the_check_sees_an_upward_import(tmp_path):
    """The checker itself: an estimator file importing the twin, lazily, is caught."""
    for layer in ORDER:
        (tmp_path / layer).mkdir()
    (tmp_path / "estimator" / "bad.py").write_text(
        "def f():\n    from electrolocation.twin.field import FieldModel\n    return FieldModel\n")
    (tmp_path / "models" / "worse.py").write_text("from ..estimator import loop\n")
    (tmp_path / "twin" / "bare.py").write_text("import models.scene\n")
    bad = layer_violations(tmp_path)
    assert any("estimator/bad.py:2: estimator imports twin" in b for b in bad), bad
    assert any("models/worse.py:1: models imports estimator" in b for b in bad), bad
    assert any("twin/bare.py:1: twin imports bare models" in b for b in bad), bad


@pytest.mark.parametrize("module", PURE)
def test_maths_imports_no_mujoco_serial_rerun(module):
    code = (f"import sys, {module}; bad = [m for m in ('mujoco', 'serial', 'rerun') if m in sys.modules]; "
            "print(','.join(bad)); sys.exit(1 if bad else 0)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, f"{module} pulls in {p.stdout.strip()} {p.stderr}"


def test_one_installed_namespace():
    """The installed distribution has one top-level name, ``electrolocation``."""
    from importlib.metadata import distribution
    top = distribution("electrolocation").read_text("top_level.txt")
    assert top is not None and top.split() == ["electrolocation"], top
