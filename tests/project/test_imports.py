"""Imports sit at the top of library modules (issue 31): an import inside a function is allowed only
in the command line's modules (``lab/commands/``, ``lab/cli.py``, and ``lab/args.py`` and
``lab/profiles.py``, which build the parsers at start-up: ``electrolocate --help`` loads no field,
rig or viewer code) and for the documented lazy loads below, each a heavy library or one of our
modules that loads one (numba, MuJoCo, rerun's servers) where only some runs need it."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LAYERS = ("models", "estimator", "twin", "hardware", "lab")
EXEMPT = ("lab/commands/", "lab/cli.py", "lab/args.py", "lab/profiles.py")

# heavy third-party libraries, loaded where first needed: plotting, meshes, MuJoCo, rerun,
# Gymnasium, Dask, progress bars, the serial port, scipy's submodules, numba
LAZY_LIBRARIES = {"matplotlib", "trimesh", "mujoco", "rerun", "gymnasium", "dask", "distributed",
                  "tqdm", "serial", "scipy", "numba", "PIL", "pyarrow", "psutil"}
# our modules that load numba (the compiled loops, the columns' series loops; the boundary-element solve, needed only by a
# scene with [field] shapes/spheres = "bem"), MuJoCo (the twin) or rerun's viewer and servers
LAZY_OURS = {
    "electrolocation.estimator.kernels", "electrolocation.estimator.filter_kernels",
    "electrolocation.twin.field_kernels", "electrolocation.twin.column_kernels", "electrolocation.twin.bem",
    "electrolocation.twin.sim",
    "electrolocation.twin.render", "electrolocation.twin.plugin", "electrolocation.lab.rerun_scene",
    "electrolocation.lab.web",
}


def in_function_imports(path: Path):
    tree = ast.parse(path.read_text())
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    yield node.lineno, [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0:
                    # ``from package import module`` names the module; ``from module import name`` the module
                    yield node.lineno, [f"{node.module}.{a.name}" for a in node.names]


def allowed(name: str) -> bool:
    if name.split(".")[0] in LAZY_LIBRARIES:
        return True
    return any(name == m or name.startswith(m + ".") for m in LAZY_OURS)


def test_imports_sit_at_the_top_of_library_modules():
    found = []
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(EXEMPT):
                continue
            for line, modules in in_function_imports(path):
                found += [f"{rel}:{line}: import {m}" for m in modules if not allowed(m)]
    assert not found, "imports inside functions (move them to the top of the module):\n" + "\n".join(found)
