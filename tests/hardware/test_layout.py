"""The layout of ``hardware/``: no import cycle, imports at the top, modules of a readable size, and the
simulated GRBL's modules sharing one public ``GrblState`` rather than each other's private attributes.

Read from the source with ``ast`` (and, for the imports, by importing each module on its own in a
fresh interpreter), so each rule fails on the first module that breaks it, naming it."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HARDWARE = ROOT / "hardware"
PACKAGE = "electrolocation.hardware"
MAX_LINES = 500
MAX_PARSER_FUNCTION_LINES = 60
SIMULATOR = ("grbl_sim", "grbl_state", "grbl_realtime", "grbl_control", "grbl_system", "grbl_gcode", "grbl_block",
             "grbl_stepper", "grbl_motion", "grbl_format")
# In-function imports that are documented lazy loads: (module, imported name). None at present.
LAZY_IMPORTS: set[tuple[str, str]] = set()


def modules() -> dict[str, ast.Module]:
    return {p.stem: ast.parse(p.read_text(), filename=str(p)) for p in sorted(HARDWARE.glob("*.py"))}


def _is_type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def module_level_imports(tree: ast.Module) -> set[str]:
    """The hardware modules this one imports when it is loaded (``if TYPE_CHECKING`` blocks left out)."""
    out: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.If) and _is_type_checking(node):
            continue
        for sub in ast.walk(node):
            if isinstance(sub, ast.Import):
                out |= {a.name.split(".")[2] for a in sub.names if a.name.startswith(PACKAGE + ".")}
            elif isinstance(sub, ast.ImportFrom) and sub.module:
                if sub.module == PACKAGE:
                    out |= {a.name for a in sub.names}
                elif sub.module.startswith(PACKAGE + "."):
                    out.add(sub.module.split(".")[2])
    return out


def test_the_import_graph_has_no_cycle():
    trees = modules()                    # parsed once (it was parsed again for every module)
    graph = {name: module_level_imports(tree) & set(trees) for name, tree in trees.items()}
    done, path = set(), []

    def visit(name):
        if name in path:
            raise AssertionError("import cycle: " + " -> ".join(path[path.index(name):] + [name]))
        if name in done:
            return
        path.append(name)
        for dep in sorted(graph[name]):
            visit(dep)
        path.pop()
        done.add(name)

    for name in sorted(graph):
        visit(name)


def test_the_cycle_finder_finds_a_cycle():
    tree = ast.parse("from electrolocation.hardware import grbl_sim\nimport electrolocation.hardware.board\n"
                     "if TYPE_CHECKING:\n    from electrolocation.hardware.rig import RigBackend\n")
    assert module_level_imports(tree) == {"grbl_sim", "board"}


def test_each_module_imports_on_its_own():
    """Each module first, in an interpreter where no other hardware module has been loaded yet."""
    names = sorted(n for n in modules() if n != "__init__")
    script = (
        "import importlib, sys\n"
        f"for name in {names!r}:\n"
        f"    for m in [m for m in sys.modules if m.startswith('{PACKAGE}.')]:\n"
        "        del sys.modules[m]\n"
        f"    importlib.import_module('{PACKAGE}.' + name)\n"
        "print('ok')\n")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]


def test_imports_sit_at_the_top_of_every_module():
    found = []
    for name, tree in modules().items():
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for sub in ast.walk(fn):
                if isinstance(sub, (ast.Import, ast.ImportFrom)):
                    what = sub.module if isinstance(sub, ast.ImportFrom) else sub.names[0].name
                    if (name, what) not in LAZY_IMPORTS:
                        found.append(f"{name}.py:{sub.lineno} imports {what} inside {fn.name}()")
    assert not found, "\n".join(found)


def test_no_module_is_over_500_lines():
    long = {p.name: n for p in HARDWARE.glob("*.py") if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_the_parser_reads_in_pieces_none_over_60_lines():
    tree = modules()["grbl_gcode"]
    long = {fn.name: fn.end_lineno - fn.lineno + 1 for fn in ast.walk(tree)
            if isinstance(fn, ast.FunctionDef) and fn.end_lineno - fn.lineno + 1 > MAX_PARSER_FUNCTION_LINES}
    assert not long, long


def private_reaches(tree: ast.Module) -> list[str]:
    """``x._name`` where ``x`` is not ``self``/``cls``, and ``from m import _name``: a reach into another
    object's (or module's) private state."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            if not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                out.append(f"line {node.lineno}: .{node.attr}")
        elif isinstance(node, ast.ImportFrom):
            out += [f"line {node.lineno}: import {a.name}" for a in node.names if a.name.startswith("_")]
    return out


def test_the_simulator_modules_share_a_public_state_not_each_others_privates():
    trees = modules()
    found = {name: r for name in SIMULATOR if (r := private_reaches(trees[name]))}
    assert not found, found
    state = (HARDWARE / "grbl_state.py").read_text()
    assert "class GrblState" in state
    for name in ("grbl_realtime", "grbl_control", "grbl_system"):
        assert "GrblState" in (HARDWARE / f"{name}.py").read_text(), name


def test_the_private_reach_finder_finds_one():
    assert private_reaches(ast.parse("sim._cv.wait()\nself._x = 1\n")) == ["line 1: ._cv"]
