"""The field sensor as a MuJoCo engine plugin (electrolocation.twin.plugin, twin/plugin/field_sensor.c):
it reads what the Python path reads, per model, in threads, in an exported model; and the fallback."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from electrolocation.models.scene import MATERIALS_S_PER_M, SceneObject, load_scene
from electrolocation.twin import mjcf, plugin
from electrolocation.twin.field import FieldModel
from electrolocation.twin.sim import Twin
from tests.helpers import cli, run_cli

pytestmark = pytest.mark.skipif(not plugin.available(), reason=f"plugin not built: {plugin.unavailable_reason()}")
ROOT = Path(__file__).resolve().parents[2]


def _mixed(images: bool):
    """Spheres (conductor, insulator), a rotated ellipsoid, grouped objects and two columns."""
    base = load_scene("large-steel-fresh").with_field("dipole")
    c = 0.5 ** 0.5
    rot = (c, -c, 0.0, c, c, 0.0, 0.0, 0.0, 1.0)
    objs = (
        SceneObject("steel", "sphere", (0.03, 0.02, -0.07), 0.0125, MATERIALS_S_PER_M["440C"]),
        SceneObject("delrin", "sphere", (-0.04, 0.01, -0.065), 0.01, MATERIALS_S_PER_M["delrin"]),
        SceneObject("egg", "ellipsoid", (0.0, -0.045, -0.075), 0.02, MATERIALS_S_PER_M["440C"],
                    semi_axes_m=(0.02, 0.01, 0.008), rotation=rot),
        SceneObject("g1", "sphere", (0.06, -0.03, -0.08), 0.004, MATERIALS_S_PER_M["440C"], group="grp"),
        SceneObject("g2", "cylinder", (-0.07, -0.05, -0.08), 0.005, MATERIALS_S_PER_M["delrin"], group="grp"),
        SceneObject("col", "cylinder", (0.05, 0.06, -0.08), 0.006, MATERIALS_S_PER_M["440C"]),
    )
    return replace(base, name=f"mixed-{images}", objects=objs, boundary_images=images)


def _mixed_exact():
    """The exact field: a near steel sphere and a near one with a double layer (both their series), a far
    small sphere (Eq. 1) and a column, with the tank's reflections."""
    from electrolocation.models.scene import DOUBLE_LAYER_DEFAULTS
    base = load_scene("large-steel-fresh")
    c_dl, r_ct = DOUBLE_LAYER_DEFAULTS["fresh"]
    objs = (
        SceneObject("steel", "sphere", (0.03, 0.02, -0.07), 0.0125, MATERIALS_S_PER_M["440C"]),
        SceneObject("layer", "sphere", (-0.04, 0.01, -0.065), 0.01, MATERIALS_S_PER_M["440C"],
                    double_layer_f_per_m2=c_dl, charge_transfer_ohm_m2=r_ct),
        SceneObject("far", "sphere", (0.06, -0.05, -0.12), 0.002, MATERIALS_S_PER_M["440C"]),
        SceneObject("col", "cylinder", (0.05, 0.06, -0.08), 0.006, MATERIALS_S_PER_M["440C"]),
    )
    return replace(base, name="mixed-exact", objects=objs)


POSES = np.array([[0.0, 0.0], [0.012, -0.02], [-0.03, 0.025], [0.045, 0.03], [-0.05, -0.04], [0.02, 0.05]])


@pytest.mark.parametrize("images", [False, True])
def test_plugin_agrees_with_the_callback_and_the_numpy_reference(images):
    scene = _mixed(images)
    a, b = Twin(scene, sensor="plugin"), Twin(scene, sensor="callback")
    assert a.sensor_path == "plugin" and b.sensor_path == "callback"
    ref = FieldModel(scene)
    try:
        for xy in POSES:
            a.reset(xy)
            b.reset(xy)
            (sa, oa), (sb, ob) = a.sense(), b.sense()
            # the numpy form (FieldModel.perturbation), an independent summation of the same terms
            tips = a.data.site_xpos[a._site_ids]
            dphi = ref.perturbation(tips[None, 2:4], tips[None, 0], tips[None, 1], a.object_centres_m())
            numpy_ref = dphi[0, 0] - dphi[0, 1]
            assert abs(sa) > 1e-9
            assert sa == pytest.approx(sb, rel=1e-12, abs=0.0)
            assert sa == pytest.approx(numpy_ref, rel=1e-11, abs=0.0)
            assert oa == pytest.approx(ob, rel=1e-12, abs=0.0)
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("name", ["large-steel-fresh", "small-delrin-salt", "mixed-exact"])
def test_plugin_reads_the_exact_sphere_series_as_the_callback(name):
    """The exact spheres' series with the tank's reflections (field_kernels.spheres) in C, against the
    callback to 1e-12 and against the numpy series (twin/sphere.py's tank_perturbation) to 1e-9."""
    from electrolocation.twin.field import object_models
    scene = _mixed_exact() if name == "mixed-exact" else load_scene(name)
    models = object_models(scene)
    assert scene.field_model == "exact" and "sphere-series" in models
    if name == "mixed-exact":
        assert models == ("sphere-series", "sphere-series", "sphere-far-dipole", "column-line-dipoles")
    a, b = Twin(scene, sensor="plugin"), Twin(scene, sensor="callback")
    assert a.sensor_path == "plugin" and b.sensor_path == "callback"
    ref = FieldModel(scene)
    try:
        for xy in POSES[1:]:
            a.reset(xy)
            b.reset(xy)
            (sa, oa), (sb, ob) = a.sense(), b.sense()
            tips = a.data.site_xpos[a._site_ids]
            dphi = ref.perturbation(tips[None, 2:4], tips[None, 0], tips[None, 1], a.object_centres_m())
            assert abs(sa) > 1e-9
            assert sa == pytest.approx(sb, rel=1e-12, abs=0.0)
            assert oa == pytest.approx(ob, rel=1e-12, abs=0.0)
            assert sa == pytest.approx(dphi[0, 0] - dphi[0, 1], rel=1e-9, abs=0.0)
    finally:
        a.close()
        b.close()


def test_amplifier_state_follows_a_gain_switch():
    scene = load_scene("small-steel-fresh").with_field("dipole")
    twin = Twin(scene, start_xy_m=[0.01, 0.012], sensor="plugin")
    try:
        s, o = twin.sense()
        assert o == pytest.approx(np.clip(scene.amplifier.gain * s, -10, 10), rel=1e-15)
        twin.electronics.set_gain(scene.amplifier.gain * 1e3)       # far into the rails
        s2, o2 = twin.sense()
        assert s2 == s and o2 == pytest.approx(np.sign(s) * scene.amplifier.rail_v, rel=1e-15)
    finally:
        twin.close()


@pytest.mark.parametrize("field", ["dipole", "exact"])
def test_default_twin_uses_the_plugin_and_no_process_callback(field):
    twin = Twin(load_scene("large-delrin-fresh").with_field(field), start_xy_m=[0.01, 0.0])
    try:
        assert twin.sensor_path == "plugin"
        seen = []
        mujoco.set_mjcb_sensor(lambda m, d, stage: seen.append(stage))
        try:
            twin.sense()
        finally:
            mujoco.set_mjcb_sensor(None)
        # the model has no user sensor: MuJoCo calls the process callback, but nothing of the twin's
        # depends on it (the value is the plugin's)
        assert twin.sense()[0] == pytest.approx(
            FieldModel(twin.scene).carriage_signal_v(np.array([[0.01, 0.0]]))[0], rel=1e-12)
    finally:
        twin.close()


@pytest.mark.parametrize("name, field", [("large-steel-fresh", "dipole"), ("global-six-cylinders", "dipole"),
                                         ("large-steel-fresh", "exact")])
def test_a_rig_with_imperfections_reads_the_same_through_the_plugin(name, field):
    """RigState.pose_signal_v (carriage error, misalignment, drifting water, baseline) in C: two rigs
    drawn from one seed, advanced alike, one twin on each path (exact: the drifting water changes the
    sphere's c_n too)."""
    from electrolocation.twin.realism import RigState
    scene = load_scene(name).with_field(field)
    rigs = [RigState(scene, np.random.default_rng(5)) for _ in range(2)]
    assert rigs[0].active and rigs[0].imperfections.sensor_misalignment_m != 0
    a = Twin(rigs[0].scene, rig=rigs[0], sensor="plugin")
    b = Twin(rigs[1].scene, rig=rigs[1], sensor="callback")
    assert a.sensor_path == "plugin"
    fields = set()
    try:
        prev = np.zeros(2)
        for xy in POSES[1:]:
            for rig, twin in zip(rigs, (a, b)):
                rig.moved(prev, xy)
                rig.advance(30.0)          # the water and the baseline drift
                twin.reset(xy)
            fields.add(id(rigs[0].field))
            (sa, oa), (sb, ob) = a.sense(), b.sense()
            assert sa == pytest.approx(sb, rel=1e-12, abs=0.0) and oa == pytest.approx(ob, rel=1e-12, abs=0.0)
            # an independent form: the rig's own reference, the tips shifted by true_tips
            assert sa == pytest.approx(rigs[0].carriage_signal_v(a.position()), rel=1e-9)
            prev = xy
        assert len(fields) > 1                # the plugin followed a rebuilt field
    finally:
        a.close()
        b.close()


def test_two_twins_in_two_threads_read_their_own_scenes():
    scenes = [load_scene("small-steel-fresh").with_field("dipole"), load_scene("global-six-cylinders")]
    twins = [Twin(s, sensor="plugin") for s in scenes]
    rng = np.random.default_rng(3)
    paths = [rng.uniform(-0.04, 0.04, (40, 2)) for _ in twins]
    expected = [FieldModel(s).carriage_signal_v(p) for s, p in zip(scenes, paths)]
    got = [np.empty(40), np.empty(40)]
    barrier = threading.Barrier(2)

    def run(i):
        barrier.wait()
        for k, xy in enumerate(paths[i]):
            twins[i].reset(xy)
            twins[i].step(2)                 # MuJoCo releases the GIL: the threads interleave
            twins[i].reset(xy)
            got[i][k] = twins[i].sense()[0]

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert mujoco.get_mjcb_sensor() is None
        for g, e in zip(got, expected):
            np.testing.assert_allclose(g, e, rtol=1e-11, atol=0.0)
        assert not np.allclose(expected[0], expected[1])
    finally:
        for t in twins:
            t.close()


def test_fallback_when_the_library_is_hidden_agrees_and_warns_once(tmp_path):
    scene = _mixed(True)
    twin = Twin(scene, start_xy_m=[0.012, -0.02], sensor="plugin")
    try:
        value = twin.sense()
    finally:
        twin.close()
    code = (
        "import sys\n"
        "from tests.twin.test_plugin import _mixed\n"
        "from electrolocation.twin.sim import Twin\n"
        "ts = [Twin(_mixed(True), start_xy_m=[0.012, -0.02]) for _ in range(2)]\n"
        "assert all(t.sensor_path == 'callback' for t in ts)\n"
        "print(repr(ts[0].sense()[0]), repr(ts[1].sense()[1]))\n")
    env = dict(os.environ, ELECTROLOCATION_NO_PLUGIN="1")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s, o = (float(v) for v in r.stdout.split())
    assert s == pytest.approx(value[0], rel=1e-12, abs=0.0) and o == pytest.approx(value[1], rel=1e-12, abs=0.0)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "plugin is not available" in lines[0] and plugin.HIDE_ENV in lines[0], lines


@pytest.mark.parametrize("field", ["dipole", "exact"])
def test_export_loads_steps_and_reads_the_twins_value(tmp_path, field):
    out = tmp_path / "tank"
    scene_file = tmp_path / "large-steel-fresh.toml"       # Eq. 1's field, or the exact sphere series
    scene_file.write_text(load_scene("large-steel-fresh").with_field(field).to_toml())
    r = run_cli("export", str(scene_file), "--out", str(out), "--at", "20,10")
    assert r.returncode == 0, r.stderr
    xml = out / "large-steel-fresh.xml"
    assert 'file="' not in xml.read_text()                        # self-contained: no asset files
    assert "README.txt" in os.listdir(out) and "view.py" in os.listdir(out)
    twin = Twin(load_scene("large-steel-fresh").with_field(field), start_xy_m=[0.02, 0.01])
    try:
        want = twin.sense()
    finally:
        twin.close()
    # in a fresh process that loads only the exported library (the package's own is hidden)
    code = (
        "import sys, mujoco\n"
        f"mujoco.mj_loadPluginLibrary({str(out / 'plugin' / plugin.library_path().name)!r})\n"
        f"m = mujoco.MjModel.from_xml_path({str(xml)!r}); d = mujoco.MjData(m)\n"
        "mujoco.mj_resetDataKeyframe(m, d, 0); mujoco.mj_forward(m, d)\n"
        "a = (float(d.sensordata[0]), float(d.sensordata[1]))\n"
        "mujoco.mj_step(m, d, 20)\n"
        "print(repr(a[0]), repr(a[1]), repr(float(d.sensordata[0])), float(d.qpos[0]), float(d.qpos[1]))\n")
    env = dict(os.environ, ELECTROLOCATION_NO_PLUGIN="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s0, o0, s20, x, y = (float(v) for v in r.stdout.split())
    assert s0 == pytest.approx(want[0], rel=1e-12) and o0 == pytest.approx(want[1], rel=1e-12)
    assert (x, y) == pytest.approx((0.02, 0.01), abs=1e-5)        # the carriage holds its home
    assert s20 == pytest.approx(want[0], rel=1e-3)


# The refusals run the command line in this process (tests.helpers.cli: the exit status and stderr a
# child gives, without an interpreter's start-up each); the export above runs as a user runs it.

def test_export_refuses_a_file_as_folder(capsys, tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    code, _, err = cli(capsys, "export", "large-steel-fresh", "--out", str(f))
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_export_refuses_an_unwritable_or_occupied_folder_in_one_line(capsys, tmp_path):
    """An --out that cannot be written (a traceback before) and a folder with an earlier export (its
    files were replaced without a word) get one line and exit 2; --overwrite replaces."""
    def export(*argv):
        return cli(capsys, "export", "global-six-cylinders", *argv)
    code, _, err = export("--out", "/proc/electrolocation-export")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "cannot write" in err, err
    out = tmp_path / "tank"
    assert export("--out", str(out))[0] == 0
    (out / "README.txt").write_text("my notes")
    code, _, err = export("--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--overwrite" in err, err
    assert (out / "README.txt").read_text() == "my notes"
    assert export("--out", str(out), "--overwrite")[0] == 0
    assert (out / "README.txt").read_text() != "my notes"


@pytest.mark.slow
def test_install_without_a_compiler_still_installs(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    env = dict(os.environ, CC="/nonexistent", PIP_DISABLE_PIP_VERSION_CHECK="1")
    r = subprocess.run([str(venv / "bin" / "pip"), "install", "--no-deps", str(ROOT)], env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    code = ("from electrolocation.twin import plugin; from electrolocation.twin.sim import Twin;"
            "from electrolocation.models.scene import load_scene;"
            "t = Twin(load_scene('large-steel-fresh'), start_xy_m=[0.02, 0.01]); print(t.sensor_path, repr(t.sense()[0]))")
    r = subprocess.run([str(venv / "bin" / "python"), "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == "callback"
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1


def test_exported_model_renders_headless(tmp_path):
    from electrolocation.twin import export
    paths = export.export_scene(load_scene("global-six-cylinders"), tmp_path / "six", start_xy_m=[0.03, -0.02])
    code = (
        "import sys, mujoco, numpy as np\n"
        f"mujoco.mj_loadPluginLibrary({str(paths['library'])!r})\n"
        f"m = mujoco.MjModel.from_xml_path({str(paths['xml'])!r}); d = mujoco.MjData(m)\n"
        "mujoco.mj_resetDataKeyframe(m, d, 0); mujoco.mj_forward(m, d)\n"
        "r = mujoco.Renderer(m, 240, 320); r.update_scene(d, camera='top'); img = r.render()\n"
        f"np.save({str(tmp_path / 'img.npy')!r}, img)\n"
        "print(repr(float(d.sensordata[0])))\n")
    env = dict(os.environ, ELECTROLOCATION_NO_PLUGIN="1", MUJOCO_GL="egl")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    if r.returncode != 0 and ("EGL" in r.stderr or "GL" in r.stderr):
        pytest.skip(f"no headless GL here: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    img = np.load(tmp_path / "img.npy")
    assert img.shape == (240, 320, 3) and img.std() > 5          # a picture, not a blank frame
    twin = Twin(load_scene("global-six-cylinders"), start_xy_m=[0.03, -0.02])
    try:
        assert float(r.stdout) == pytest.approx(twin.sense()[0], rel=1e-9)
    finally:
        twin.close()


def test_a_field_model_the_plugin_lacks_keeps_the_callback():
    scene = load_scene("large-steel-fresh")
    ok, why = plugin.covers(scene.with_field("dipole"))
    assert ok, why
    ok, why = plugin.covers(scene)              # exact: the sphere's series, in the plugin
    assert ok, why
    twin = Twin(scene, start_xy_m=[0.01, 0.0], sensor="callback")
    try:
        assert twin.sensor_path == "callback"
        assert twin.sense()[0] == pytest.approx(
            FieldModel(scene).carriage_signal_v(np.array([[0.01, 0.0]]))[0], rel=1e-12)
    finally:
        twin.close()
    ok, why = plugin.covers(load_scene("global-six-cylinders"))    # exact, but columns only
    assert ok, why

    class Other:                       # a scene naming a field model the plugin has not got
        def __getattr__(self, name):
            return "multipole" if name == "field_model" else getattr(scene, name)

    ok, why = plugin.covers(Other())
    assert not ok and "multipole" in why


def test_the_plugins_field_keeps_its_partition_when_the_rigs_field_moves_a_sphere():
    """write_field in the configured partition: a field whose far-sphere call differs (here the whole
    dipole model: no series) still fills the configured sphere's c_n slots, at its own water."""
    exact = _mixed_exact()
    layout = FieldModel(exact)
    other = FieldModel(exact.with_field("dipole"))
    assert layout.is_exact_sphere.sum() == 2 and not other.is_exact_sphere.any()
    ks, kc = int(layout.is_dipole_solid.sum()), len(layout._column_strength)
    n = plugin.S_FIELD + 9 * ks + kc + layout._sphere_coef.size + len(layout._sphere_cstar)
    want, got = np.full(n, np.nan), np.full(n, np.nan)
    plugin.write_field(want, 0, layout)
    plugin.write_field(got, 0, other, layout)
    np.testing.assert_array_equal(got[plugin.S_K:], want[plugin.S_K:])
    a = plugin.S_FIELD + 9 * ks + kc
    np.testing.assert_array_equal(got[a:a + layout._sphere_coef.size], layout._sphere_coef.reshape(-1))


def test_auto_keeps_the_callback_for_many_exact_spheres():
    """More exact-series spheres than AUTO_MAX_SERIES_SPHERES: "auto" takes the callback (faster
    there), saying why; a twin that asks for the plugin still gets it."""
    scene = load_scene("debris-1000-small-steel-fresh")
    assert plugin.series_spheres(scene) > plugin.AUTO_MAX_SERIES_SPHERES
    assert plugin.series_spheres(scene.with_field("dipole")) == 0
    twin = Twin(scene)
    try:
        assert twin.sensor_path == "callback" and "exact series" in twin.sensor_path_reason
    finally:
        twin.close()
    if plugin.available():
        twin = Twin(scene, sensor="plugin")
        try:
            assert twin.sensor_path == "plugin"
        finally:
            twin.close()
    assert plugin.series_spheres(load_scene("large-steel-fresh")) == 1
