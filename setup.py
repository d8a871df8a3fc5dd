"""Build the field sensor's MuJoCo engine plugin (twin/plugin/field_sensor.c, with the boundary-element
objects' carriage table in twin/plugin/bem_sensor.c) at ``pip install``.

Everything else about the package is in pyproject.toml; this file only adds the one optional
C extension. Why a plain setuptools extension and not scikit-build-core: the plugin is one C
file with no dependency but mujoco's headers and engine library, both of which the mujoco wheel
ships, so it needs neither CMake nor a second build backend; setuptools is already the backend, and
its ``build_ext`` can be told to carry on when the compiler is missing or fails, which is what
keeps the install working on a machine without a compiler (the Python sensor callback is then the
fallback; electrolocation.twin.plugin says so in one line at run time).

The library is a shared object that MuJoCo loads with ``mj_loadPluginLibrary`` (its
``mjPLUGIN_LIB_INIT`` constructor registers the plugin); it is built as an extension module named
``electrolocation.twin._field_plugin`` only so that setuptools puts it beside the package. It
links to ``libmujoco.so.X.Y.Z`` by its soname, which the process that imported mujoco has loaded
already, whichever environment the build found it in.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

WARN = "electrolocation: the field sensor plugin was not built ({}); the twin will use the Python sensor callback"


def _mujoco_paths():
    """(include dir, library dir, library file name) of the mujoco the build sees."""
    import mujoco

    root = Path(mujoco.__file__).resolve().parent
    libs = sorted(p.name for p in root.glob("libmujoco.so*") if p.name != "libmujoco.so") or \
        sorted(p.name for p in root.glob("libmujoco*.dylib")) or sorted(p.name for p in root.glob("mujoco*.lib"))
    if not (root / "include" / "mujoco" / "mujoco.h").exists() or not libs:
        raise RuntimeError(f"mujoco at {root} has no headers or engine library")
    return str(root / "include"), str(root), libs[0]


class OptionalBuildExt(build_ext):
    """build_ext that finds mujoco at build time and never fails the install."""

    def run(self):
        try:
            inc, libdir, libname = _mujoco_paths()
        except Exception as exc:  # noqa: BLE001 - any reason leaves the fallback
            print(WARN.format(f"mujoco's headers: {exc}"), file=sys.stderr)
            return
        for ext in self.extensions:
            ext.include_dirs.append(inc)
            ext.library_dirs.append(libdir)
            if libname.startswith("lib") and ".so" in libname:
                ext.extra_link_args.append(f"-l:{libname}")
            else:
                ext.libraries.append(Path(libname).stem.removeprefix("lib"))
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - a missing or failing compiler
            print(WARN.format(f"{type(exc).__name__}: {exc}"), file=sys.stderr)

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001
            print(WARN.format(f"{type(exc).__name__}: {exc}"), file=sys.stderr)

    def get_export_symbols(self, ext):
        return []          # a MuJoCo plugin library, not a Python module: no PyInit_ symbol

    def get_outputs(self):
        # only what was built: a skipped extension must not be listed for the wheel
        return [p for p in super().get_outputs() if os.path.exists(p)]


setup(
    ext_modules=[Extension(
        "electrolocation.twin._field_plugin",
        sources=["twin/plugin/field_sensor.c", "twin/plugin/bem_sensor.c"],
        depends=["twin/plugin/bem_sensor.h"],
        # portable flags (no -march=native, which measured 1.6x on the 200-object lattice's sums but
        # makes a wheel or a shared install fail on an older CPU); IEEE arithmetic (no -ffast-math:
        # the terms are summed in the order the Python path sums them)
        extra_compile_args=["-O3", "-std=c11", "-fno-math-errno", "-fno-trapping-math"],
        py_limited_api=False,
    )],
    cmdclass={"build_ext": OptionalBuildExt},
)
