"""A scene's MuJoCo model as a self-contained folder that MuJoCo's own viewer opens with the live
field sensor (``electrolocate export SCENE --out DIR``).

The folder holds:

* ``<scene>.xml``: the MJCF, with the field sensor plugin's instance and its configuration
  (attributes and ``<custom><numeric>`` fields, :mod:`electrolocation.twin.plugin`); mesh targets
  are inline (``<mesh vertex=...>``) and the tank and gantry name no files, so there are no
  other assets (tests/twin/test_plugin.py checks that the MJCF names no file);
* ``plugin/<library>``: a copy of the built plugin library (its original path is in the README);
* ``view.py``: loads that library with ``mujoco.mj_loadPluginLibrary`` and opens the viewer;
* ``README.txt``: how to open it.

MuJoCo's XML writer prints numbers with 6 significant digits; the plugin's numeric fields (the
polarisation tensors, the columns' strengths and radii, the quadrature nodes) are rewritten here
with 17, so the field the exported model reads is the twin's bit for bit, at object positions
that 6 digits write exactly (the built-in scenes' millimetre positions).
"""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from electrolocation.twin import mjcf
from electrolocation.twin import plugin as field_plugin

VIEW_SCRIPT = '''"""Open {xml} in MuJoCo's viewer with the electrolocation field sensor plugin loaded."""
import os
import sys

import mujoco
import mujoco.viewer

here = os.path.dirname(os.path.abspath(__file__))
mujoco.mj_loadPluginLibrary(os.path.join(here, "plugin", "{lib}"))
mujoco.viewer.launch_from_path(os.path.join(here, "{xml}") if len(sys.argv) < 2 else sys.argv[1])
'''

README = """{scene}: the electrolocation twin's MuJoCo model with its field sensor as an engine plugin.

  {xml}            the MJCF (self-contained: the plugin's configuration is inside it)
  plugin/{lib}   the field sensor plugin (built from {src})
  view.py          loads the plugin and opens the viewer

Open it in MuJoCo's viewer (needs mujoco {mj}; the sensor panel, F4, shows field_signal and
field_output live as you drag the carriage, Ctrl + right mouse on a slide):

  python {dir}/view.py

or, where the electrolocation package is installed (its `mujoco.plugins` entry point loads the
plugin at `import mujoco`):

  python -m mujoco.viewer --mjcf={dir}/{xml}

From C, or MuJoCo's `simulate`/Studio binaries: load the library first with
mj_loadPluginLibrary("{dir}/plugin/{lib}"), or copy it into the binary's plugin folder
(`mujoco_plugin/` beside the executable). The plugin was built against mujoco {mj}'s headers; it
refuses to register with another minor release.
"""


def _exact_numerics(xml_text: str, model: mujoco.MjModel) -> str:
    """``xml_text`` with every ``<numeric>`` field's data written at 17 significant digits."""
    root = ET.fromstring(xml_text)
    for el in root.iter("numeric"):
        nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, el.get("name"))
        adr, size = int(model.numeric_adr[nid]), int(model.numeric_size[nid])
        el.set("data", " ".join(repr(float(v)) for v in model.numeric_data[adr:adr + size]))
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def export_scene(scene, out_dir, *, start_xy_m=None) -> dict:
    """Write ``scene``'s model folder into ``out_dir`` (created); returns {"xml", "library",
    "library_source", "view"} paths. The carriage's home keyframe is ``start_xy_m`` (default the
    tank centre). Raises RuntimeError if the plugin is not available."""
    if not field_plugin.available():
        raise RuntimeError(f"the field sensor plugin is not available ({field_plugin.unavailable_reason()}); "
                           f"export needs it (reinstall with a C compiler: pip install .)")
    ok, why = field_plugin.covers(scene)
    if not ok:
        raise RuntimeError(f"scene {scene.name!r}: the field sensor plugin does not cover it: {why} "
                           f"(a copy of the scene with [field] model = \"dipole\" exports with Eq. 1's field)")
    out = Path(out_dir)
    spec = mjcf.build_spec(scene, sensor_plugin=True)
    if start_xy_m is not None:
        xy = np.asarray(start_xy_m, float).reshape(2)
        key = spec.key("home")
        key.qpos = [float(xy[0]), float(xy[1])]
        gear = [float(spec.actuator(n).gear[0]) for n in mjcf.MOTORS]
        key.ctrl = [gear[0] * xy[0], gear[1] * xy[1]]
        # the dcmotors' slew-limited setpoints start at the setpoint (as Twin.reset does)
        model = mjcf.compile_spec(spec)
        act = np.zeros(model.na)
        for i, n in enumerate(mjcf.MOTORS):
            act[model.actuator_actadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)]] = gear[i] * xy[i]
        key.act = act.tolist()
    model = mjcf.compile_spec(spec)
    out.mkdir(parents=True, exist_ok=True)
    (out / "plugin").mkdir(exist_ok=True)
    xml_name = f"{scene.name}.xml"
    (out / xml_name).write_text(_exact_numerics(spec.to_xml(), model))
    lib_src = field_plugin.library_path()
    lib = out / "plugin" / lib_src.name
    shutil.copy2(lib_src, lib)
    (out / "view.py").write_text(VIEW_SCRIPT.format(xml=xml_name, lib=lib_src.name))
    (out / "README.txt").write_text(README.format(scene=scene.name, xml=xml_name, lib=lib_src.name, src=lib_src,
                                                  mj=mujoco.__version__, dir=out))
    return {"xml": out / xml_name, "library": lib, "library_source": lib_src, "view": out / "view.py"}
