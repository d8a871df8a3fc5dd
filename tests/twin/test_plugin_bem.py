"""The field sensor plugin on boundary-element objects (twin/plugin/bem_sensor.c): the carriage table
travels in the model and the plugin reads it in the Python path's operations, to the bit; the poses
the table does not serve (moved objects, tips out of the carriage's rigid pattern, a stencil by an
object) are NaN in the plugin and the twin reads them by the Python path; what the plugin does not
carry (the rig's imperfections on bem objects, native batches) is refused by name. Small meshes
(BEM_PANELS 320, coarse columns) keep the set-up to seconds; the tables go to a fresh cache."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from electrolocation.models.scene import load_scene, parse_scene
from electrolocation.twin import field_bem_objects as fbo
from electrolocation.twin import plugin
from electrolocation.twin.field import FieldModel, object_models
from electrolocation.twin.sim import Twin

pytestmark = pytest.mark.skipif(not plugin.available(), reason=f"plugin not built: {plugin.unavailable_reason()}")
ROOT = Path(__file__).resolve().parents[2]
PANELS = 320          # the sphere's mesh: its top 18.7 mm under the tips, far from the clearance rule
SIX = ("aluminium_24mm", "steel_13mm", "delrin_25mm", "pvc_19mm", "brass_16mm", "graphite_10mm")


def sphere_text(key: str = 'spheres = "bem"') -> str:
    """The small steel sphere 25 mm under the tips' plane (its top 18.7 mm under them) in free space
    (a 400 mm deep tank, no mirrors), a +-12 mm workspace, ``key`` under [field]."""
    sc = load_scene("small-steel-fresh")
    t = Path(sc.source).read_text(encoding="utf-8").replace('model = "exact"', f'model = "exact"\n{key}', 1)
    t = t.replace("[0, 0, -59.35]", "[0, 0, -75]").replace("depth_mm = 160", "depth_mm = 400", 1)
    t = t.replace("boundary_images = true", "boundary_images = false", 1)
    t = t.replace("x_mm = [-50, 50]\ny_mm = [-50, 50]", "x_mm = [-12, 12]\ny_mm = [-12, 12]")
    t = t.replace("x_mm = [-40, 40]\ny_mm = [-40, 40]", "x_mm = [-6, 6]\ny_mm = [-6, 6]")
    return t.replace("half_width_mm = 40", "half_width_mm = 6")


@pytest.fixture(scope="module")
def small_mesh(tmp_path_factory):
    """Coarse meshes and a cache of this module's own (the tables are built once for all its tests)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ELECTROLOCATION_CACHE", str(tmp_path_factory.mktemp("bem-cache")))
        mp.setattr(fbo, "BEM_PANELS", PANELS)
        mp.setattr(fbo, "BEM_COLUMN_MESH", {"sections": 16})
        yield


@pytest.fixture(scope="module")
def sphere_twins(small_mesh):
    sc = parse_scene(sphere_text(), source="bem-sphere.toml")
    assert object_models(sc) == ("bem",) and plugin.covers(sc) == (True, "")
    a, b = Twin(sc, sensor="plugin"), Twin(sc, sensor="callback")
    assert a.sensor_path == "plugin" and b.sensor_path == "callback"
    yield sc, a, b
    a.close()
    b.close()


def _raw_plugin(twin):
    """The plugin's own reading at the twin's state (no Python fill): mj_forward's sensors."""
    m, d = twin.model, twin.data
    flags = m.opt.disableflags
    m.opt.disableflags = flags & ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    try:
        twin._sync_amplifier()
        mujoco.mj_forward(m, d)
    finally:
        m.opt.disableflags = flags
    return float(d.sensordata[twin._sig_adr]), float(d.sensordata[twin._out_adr])


def _python(twin):
    """The twin's FieldModel reading at its sites and object centres now."""
    sites = np.ascontiguousarray(twin.data.site_xpos[twin._site_ids])
    return twin.field.tips_signal_v(sites, twin.object_centres_m())


def test_bem_sphere_on_the_table_reads_the_python_path_to_the_bit(sphere_twins):
    """Random carriage poses, some off the 2 mm grid's nodes, the table's corner cells too: the plugin's
    cubic convolution equals FieldModel's (numba _table_point) and the callback twin's, and the reading
    is the sphere's: its exact series (an independent method) within the coarse mesh's few percent."""
    sc, a, b = sphere_twins
    series = FieldModel(parse_scene(sphere_text('spheres = "series"'), source="series.toml"))
    rng = np.random.default_rng(11)
    poses = np.vstack([rng.uniform(-0.012, 0.012, (16, 2)), [[0.012, 0.012], [-0.012, 0.011]]])
    got, want = [], []
    for xy in poses:
        a.reset(xy)
        b.reset(xy)
        raw = _raw_plugin(a)
        assert raw[0] == raw[0]                                   # on the table: the plugin's own value
        s, o = a.sense()
        assert s == raw[0] and o == raw[1]
        assert s == pytest.approx(_python(a), rel=1e-12, abs=0.0)
        sb, ob = b.sense()
        assert s == pytest.approx(sb, rel=1e-12, abs=0.0) and o == pytest.approx(ob, rel=1e-12, abs=0.0)
        got.append(s)
        want.append(series.carriage_signal_v(a.position()[None])[0])
    got, want = np.array(got), np.array(want)
    assert np.abs(got - want).max() < 0.05 * np.abs(want).max()


def test_poses_off_the_table_are_nan_in_the_plugin_and_the_python_path_in_the_twin(sphere_twins):
    """A moved sphere (its body shifted in the model) and a sensor out of the carriage's rigid pattern
    (its site moved): the plugin leaves NaN (the table cannot serve them) and the twin's reading is
    the Python path's direct solve, the same as the callback twin's."""
    sc, a, b = sphere_twins
    body = mujoco.mj_name2id(a.model, mujoco.mjtObj.mjOBJ_BODY, a.model.body(a._object_ids[0]).name)
    site = a._site_ids[2]
    for what, model_field, idx, delta in (("object", "body_pos", body, (0.002, -0.001, 0.0)),
                                          ("sensor", "site_pos", site, (0.0005, 0.0, 0.0))):
        for twin in (a, b):
            getattr(twin.model, model_field)[idx] += delta
        try:
            xy = np.array([0.004, -0.003])
            a.reset(xy)
            b.reset(xy)
            assert np.isnan(_raw_plugin(a)[0]), what
            s, o = a.sense()
            assert s == pytest.approx(_python(a), rel=1e-12, abs=0.0)
            sb, ob = b.sense()
            assert s == pytest.approx(sb, rel=1e-12, abs=0.0) and o == pytest.approx(ob, rel=1e-12, abs=0.0)
        finally:
            for twin in (a, b):
                getattr(twin.model, model_field)[idx] -= delta
    a.reset(np.array([0.004, -0.003]))
    assert not np.isnan(_raw_plugin(a)[0])                      # back on the table


def test_the_exported_bem_model_is_self_contained_and_reads_the_field(sphere_twins, tmp_path):
    """``export``'s MJCF carries the table (17 digits, its NaN nodes too): a fresh interpreter that
    loads only the exported library and file reads what FieldModel reads at its sites, to 1e-12."""
    from electrolocation.twin import export
    sc, a, b = sphere_twins
    paths = export.export_scene(sc, tmp_path / "bem", start_xy_m=[0.004, -0.006])
    xml = paths["xml"].read_text()
    assert '<numeric name="field/bem_table"' in xml and '<config key="bem" value="body:' in xml
    code = (
        "import json, mujoco\n"
        f"mujoco.mj_loadPluginLibrary({str(paths['library'])!r})\n"
        f"m = mujoco.MjModel.from_xml_path({str(paths['xml'])!r}); d = mujoco.MjData(m)\n"
        "mujoco.mj_resetDataKeyframe(m, d, 0); mujoco.mj_step(m, d, 5); mujoco.mj_forward(m, d)\n"
        "ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in "
        "('emitter_pos', 'emitter_neg', 'sensor_a', 'sensor_b')]\n"
        "print(json.dumps([float(d.sensordata[0]), d.site_xpos[ids].tolist(), d.xpos.tolist()]))\n")
    env = dict(os.environ, ELECTROLOCATION_NO_PLUGIN="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import json
    s, sites, xpos = json.loads(r.stdout)
    centres = np.array(xpos)[[int(i) for i in a._object_ids]]
    want = a.field.tips_signal_v(np.ascontiguousarray(sites, dtype=float), centres)
    assert s == pytest.approx(want, rel=1e-12, abs=0.0) and want != 0.0


def test_nan_nodes_travel_apart_and_the_stencil_by_them_falls_back_to_bilinear(sphere_twins):
    """Nodes of the table made NaN (as the poses too near an object are): the model's XML holds no
    NaN (MuJoCo's reader warns at one; they travel as bem_nan indices), and the plugin in the model
    read back from that XML gives, at poses whose 4 x 4 stencil touches them, bilinear readings equal
    to FieldModel's, independently the bilinear form of the cell's four nodes, and NaN where a corner
    is NaN."""
    from electrolocation.twin import bem, export, mjcf
    sc, a, b = sphere_twins
    fm = FieldModel(sc)                                   # its table from the module's cache
    t = fm._bem_table
    vals = t.values_v.copy()
    i, j = len(t.x_m) // 2, len(t.y_m) // 2
    vals[i, j] = vals[i + 3, j - 2] = np.nan
    fm._bem_table = bem.CarriageTable(t.x_m, t.y_m, vals)
    spec = mjcf.build_spec(sc, sensor_plugin=True, field=fm)
    xml = export._exact_numerics(spec.to_xml(), mjcf.compile_spec(spec))
    assert not re.search(r'(data|value)="[^"]*nan', xml, re.IGNORECASE) and '<numeric name="field/bem_nan"' in xml
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in mjcf.ELECTRODE_SITES]
    h = t.x_m[1] - t.x_m[0]
    cases = {"bilinear": (t.x_m[i + 1] + 0.3 * h, t.y_m[j] + 0.6 * h),     # the NaN node in its stencil
             "nan": (t.x_m[i] - 0.4 * h, t.y_m[j] + 0.5 * h),              # a corner of its cell
             "cubic": (t.x_m[i - 3] + 0.5 * h, t.y_m[j + 3] + 0.25 * h)}   # clear of both
    for what, (x, y) in cases.items():
        d.qpos[:2] = x, y
        mujoco.mj_forward(m, d)
        s = float(d.sensordata[0])
        tips = np.ascontiguousarray(d.site_xpos[sites])
        x, y = tips[0, 0] - fm._tip_offsets[0, 0], tips[0, 1] - fm._tip_offsets[0, 1]   # as the C takes it
        py = fm._bem_table.signal_point(x, y)
        if what == "nan":
            assert np.isnan(s) and np.isnan(py)
            continue
        assert s == py
        if what == "bilinear":
            u, w = (x - t.x_m[i + 1]) / h, (y - t.y_m[j]) / h
            v = vals[i + 1:i + 3, j:j + 2]
            want = (1 - u) * (1 - w) * v[0, 0] + u * (1 - w) * v[1, 0] + (1 - u) * w * v[0, 1] + u * w * v[1, 1]
            assert s == pytest.approx(want, rel=1e-9)
        else:
            assert s == pytest.approx(t.signal_point(x, y), rel=1e-12, abs=0.0)
        assert s == pytest.approx(fm.tips_signal_v(tips, np.array([sc.objects[0].position_m])), rel=1e-12, abs=0.0)


@pytest.mark.slow
def test_the_six_column_map_with_bem_columns_agrees_on_and_off_the_table(small_mesh):
    """[field] columns = "bem" on the six-column map (a +-16 mm workspace by the brass column; 16
    sections a column, 4,896 panels, ~20 s of set-up on the loaded 2-core machine): the
    table's poses read in C, the poses by a column (the table's NaN, the line dipoles' in Python) by
    the Python path; both as the callback twin's, to 1e-12."""
    from tests.twin.test_field_bem_columns import _text
    sc = parse_scene(_text(keep=SIX, box_mm=16), source="six-bem.toml")
    assert object_models(sc) == ("bem",) * 6 and plugin.covers(sc) == (True, "")
    a, b = Twin(sc, sensor="plugin"), Twin(sc, sensor="callback")
    try:
        rng = np.random.default_rng(7)
        served = 0
        for xy in rng.uniform(-0.016, 0.016, (24, 2)):
            a.reset(xy)
            b.reset(xy)
            served += not np.isnan(_raw_plugin(a)[0])
            (sa, oa), (sb, ob) = a.sense(), b.sense()
            assert sa == pytest.approx(sb, rel=1e-12, abs=0.0) and oa == pytest.approx(ob, rel=1e-12, abs=0.0)
            assert sa == pytest.approx(_python(a), rel=1e-12, abs=0.0)
        assert 0 < served < 24                    # both kinds of pose were met
    finally:
        a.close()
        b.close()


def test_fallback_with_the_library_hidden_agrees_and_warns_once(sphere_twins):
    sc, a, b = sphere_twins
    a.reset(np.array([0.003, 0.005]))
    value = a.sense()
    code = (
        "import sys\n"
        "from electrolocation.models.scene import parse_scene\n"
        "from electrolocation.twin import field_bem_objects as fbo\n"
        "from electrolocation.twin.sim import Twin\n"
        "from tests.twin.test_plugin_bem import PANELS, sphere_text\n"
        "fbo.BEM_PANELS = PANELS\n"
        "sc = parse_scene(sphere_text(), source='bem-sphere.toml')\n"
        "ts = [Twin(sc, start_xy_m=[0.003, 0.005]) for _ in range(2)]\n"
        "assert all(t.sensor_path == 'callback' for t in ts)\n"
        "print(repr(ts[0].sense()[0]), repr(ts[1].sense()[1]))\n")
    env = dict(os.environ, ELECTROLOCATION_NO_PLUGIN="1")      # the module's cache: the table is not rebuilt
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s, o = (float(v) for v in r.stdout.split())
    assert s == pytest.approx(value[0], rel=1e-12, abs=0.0) and o == pytest.approx(value[1], rel=1e-12, abs=0.0)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "plugin" in lines[0] and "ELECTROLOCATION_NO_PLUGIN" in lines[0]


def test_what_the_plugin_does_not_carry_is_refused_by_name(sphere_twins):
    """The rig's imperfections on bem objects (misaligned sensors are off the table every reading, the
    drifting water a new table): covers() names them and the twin keeps the callback; a native batch
    (which cannot call the Python path for the poses off the table) refuses a bem twin."""
    from electrolocation.twin import batch
    from electrolocation.twin.realism import RigState
    sc, a, b = sphere_twins
    rig = RigState(sc, np.random.default_rng(5))
    assert rig.active
    ok, why = plugin.covers(rig.scene, rig)
    assert not ok and "boundary-element objects with the rig's imperfections" in why
    with pytest.raises(ValueError, match="boundary-element objects with the rig's imperfections"):
        Twin(rig.scene, rig=rig, sensor="plugin")

    class _Backend:
        twin = a
    ok, why = batch.available(_Backend())
    assert not ok and "boundary-element objects" in why
    # and without bem objects the same scene is the plugin's (the refusal is the bem objects')
    assert plugin.covers(replace(sc, field_spheres="series"), rig)[0]


def test_export_command_writes_the_bem_scene_with_its_table(sphere_twins, tmp_path):
    """``electrolocate export SCENE --out DIR`` of a bem scene file: the MJCF it writes carries the
    table and compiles with the live sensor, whose reading at the home pose is FieldModel's."""
    from tests.helpers import cli
    sc, a, b = sphere_twins
    scene_file = tmp_path / "bem-sphere.toml"
    scene_file.write_text(sphere_text(), encoding="utf-8")
    code, out, err = cli(None, "export", str(scene_file), "--out", str(tmp_path / "out"), "--at", "5,-4")
    assert code == 0, err
    xml = next((tmp_path / "out").glob("*.xml"))
    m = mujoco.MjModel.from_xml_path(str(xml))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    assert np.allclose(d.qpos[:2], [0.005, -0.004])
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in ("emitter_pos", "emitter_neg", "sensor_a",
                                                                          "sensor_b")]
    want = a.field.tips_signal_v(np.ascontiguousarray(d.site_xpos[sites]), np.array([sc.objects[0].position_m]))
    assert float(d.sensordata[0]) == pytest.approx(want, rel=1e-12, abs=0.0) and want != 0.0
