"""The compiled field sums (FieldModel.perturbation_fast, twin.field_kernels) against the numpy
form, FieldModel.perturbation, which writes the same terms as array expressions: the same numbers
to rounding, for every shape, with and without the boundary images, with objects moved (one
placement for every pose, and one per pose), on one thread or two."""

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import load_scene, parse_scene
from electrolocation.twin import field
from electrolocation.twin.field import FieldModel
from tests.helpers import central_slope
from tests.models.test_clutter import HEAD, table


def _poses(fm, n, rng, spread=0.08):
    xy = rng.uniform(-spread, spread, (n, 2))
    c = np.column_stack([xy, np.zeros(n)])
    o = fm.offsets_m
    pts = np.stack([c + o["sensor_a"], c + o["sensor_b"]], axis=1)
    return pts, c + o["emitter_pos"], c + o["emitter_neg"]


def _close(fast, ref):
    scale = np.max(np.abs(ref))
    assert scale > 0
    assert np.max(np.abs(fast - ref)) <= 1e-12 * scale


@pytest.fixture(scope="module")
def mixed():
    """300 objects: spheres, ellipsoids in random orientation, cylinders; and a mesh target."""
    return parse_scene(HEAD + table(count=300, x_mm="[-150, 150]", y_mm="[-150, 150]"), source="mixed.toml")


@pytest.mark.parametrize("images", [False, True])
@pytest.mark.parametrize("threads", [1, 2])
def test_compiled_sum_is_the_numpy_sum(mixed, monkeypatch, images, threads):
    fm = FieldModel(replace(mixed, boundary_images=images))
    assert fm.is_cylinder.any() and (~fm.is_cylinder).any()
    pts, ep, en = _poses(fm, 400, np.random.default_rng(1))
    monkeypatch.setattr(field, "FIELD_THREADS", threads)
    monkeypatch.setattr(field, "THREAD_MIN_WORK", 0)
    _close(fm.perturbation_fast(pts, ep, en), fm.perturbation(pts, ep, en))
    rng = np.random.default_rng(2)
    moved = fm.centres_m + rng.normal(0, 0.002, fm.centres_m.shape) * [1, 1, 0]
    _close(fm.perturbation_fast(pts, ep, en, moved), fm.perturbation(pts, ep, en, moved))
    per_pose = moved + rng.normal(0, 0.001, (len(pts),) + moved.shape)
    _close(fm.perturbation_fast(pts, ep, en, per_pose), fm.perturbation(pts, ep, en, per_pose))


@pytest.mark.parametrize("name", ["global-six-cylinders", "large-steel-fresh", "small-delrin-salt",
                                  "capsule-steel-fresh", "clutter-20-large-delrin-fresh"])
def test_every_built_in_kind_of_scene(name):
    """The paper's scenes (columns and spheres in the mirrored tank), a mesh target's ellipsoid,
    and clutter, over the whole workspace, the electrodes passing close to the objects."""
    fm = FieldModel(load_scene(name))
    pts, ep, en = _poses(fm, 500, np.random.default_rng(3), spread=0.15)
    _close(fm.perturbation_fast(pts, ep, en), fm.perturbation(pts, ep, en))


def test_one_pose_and_a_tilted_carriage():
    """The twin's reading: one pose, electrodes off the carriage's rigid layout (a wobble)."""
    fm = FieldModel(load_scene("global-six-cylinders"))
    pts, ep, en = _poses(fm, 1, np.random.default_rng(4))
    rng = np.random.default_rng(5)
    pts = pts + rng.normal(0, 0.002, pts.shape)
    ep, en = ep + rng.normal(0, 0.002, 3), en + rng.normal(0, 0.002, 3)
    _close(fm.perturbation_fast(pts, ep, en), fm.perturbation(pts, ep, en))
    assert fm.site_signal_v(ep[0], en[0], pts[0, 0], pts[0, 1]) == pytest.approx(
        float(np.subtract(*fm.perturbation(pts, ep, en)[0])), rel=1e-12)


@pytest.mark.parametrize("name", ["global-six-cylinders", "large-steel-fresh", "capsule-steel-fresh"])
@pytest.mark.parametrize("images", [False, True])
def test_the_one_pose_path_and_the_potential_difference(name, images):
    """A twin's reading takes FieldModel.pose_signal_v and potential_difference_v: the numpy sums'
    numbers, with the scene's centres and with moved ones (a cached set replaced when they move)."""
    fm = FieldModel(replace(load_scene(name), boundary_images=images))
    rng = np.random.default_rng(6)
    pts, ep, en = _poses(fm, 6, rng, spread=0.12)
    for i in range(len(pts)):
        moved = fm.centres_m + rng.normal(0, 0.003, fm.centres_m.shape) * [1, 1, 0]
        for centres in (None, moved, moved, fm.centres_m):
            ref = fm.perturbation(pts[i:i + 1], ep[i:i + 1], en[i:i + 1], centres)[0]
            got = fm.pose_signal_v(ep[i], en[i], pts[i, 0], pts[i, 1], centres)
            assert got == pytest.approx(ref[0] - ref[1], rel=1e-12, abs=1e-15)
        phi = fm.potential(pts[i], ep[i], en[i])
        assert fm.potential_difference_v(pts[i, 0], pts[i, 1], ep[i], en[i]) == pytest.approx(phi[0] - phi[1], rel=1e-12)


@pytest.mark.parametrize("name", ["global-six-cylinders", "large-delrin-fresh"])
def test_carriage_and_sensor_frame_signals_are_numpys_additions(name):
    """carriage_signal_v and sensor_frame_signal_v build the electrode tips in a compiled loop:
    the same numbers, to the bit, as numpy's ``carriage + offset`` tips given to site_signal_v,
    and the sensor frame is the carriage at truth - rel. Chunks give the same numbers as one pass."""
    fm = FieldModel(load_scene(name))
    rng = np.random.default_rng(8)
    xy = rng.uniform(-0.2, 0.2, (257, 2))
    c = np.column_stack([xy, np.zeros(len(xy))])
    o = fm.offsets_m
    ref = fm.site_signal_v(c + o["emitter_pos"], c + o["emitter_neg"], c + o["sensor_a"], c + o["sensor_b"])
    assert np.array_equal(fm.carriage_signal_v(xy), ref)
    assert np.array_equal(fm.carriage_signal_v(xy, chunk=50), ref)
    rel = rng.uniform(-0.2, 0.2, (64, 2))
    assert np.array_equal(fm.sensor_frame_signal_v(rel), fm.carriage_signal_v(fm.scene.truth_xy_m[None, :] - rel))
    assert np.array_equal(fm.carriage_signal_v(xy[0]), ref[:1])
    # per-pose object centres (N, K, 3) go chunk by chunk with their poses
    moved = fm.centres_m[None] + rng.normal(0, 0.003, (len(xy),) + fm.centres_m.shape) * [1, 1, 0]
    ref = fm.site_signal_v(c + o["emitter_pos"], c + o["emitter_neg"], c + o["sensor_a"], c + o["sensor_b"], moved)
    assert np.array_equal(fm.carriage_signal_v(xy, moved, chunk=50), ref)


def test_a_scene_with_no_objects_reads_nothing():
    fm = FieldModel(replace(load_scene("large-steel-fresh"), objects=()))
    pts, ep, en = _poses(fm, 3, np.random.default_rng(0))
    assert np.array_equal(fm.perturbation_fast(pts, ep, en), np.zeros((3, 2)))


def test_warm_up_loads_the_signatures_real_readings_use():
    """After warm_up(), a reading of a solid scene and of the column map (mirrors on and off)
    compiles nothing more: the virtual rig's first reply does not wait for the compiler."""
    import subprocess
    import sys
    code = """
from dataclasses import replace
import numpy as np
from electrolocation.models.scene import load_scene
from electrolocation.twin import field_kernels as fk
from electrolocation.twin.field import FieldModel
fk.warm_up()
loops = fk._FREE + fk._MIRRORED + (fk.potential_difference, fk.carriage_poses)
before = [len(k.signatures) for k in loops]
for name in ("large-steel-fresh", "global-six-cylinders"):
    for images in (False, True):
        fm = FieldModel(replace(load_scene(name), boundary_images=images))
        fm.carriage_signal_v(np.array([[0.01, 0.02]]))
        fm.site_signal_v(*(np.asarray(v) + 0.01 for v in fm.offsets_m.values()), fm.centres_m)
        fm.potential_difference_v(*(np.asarray(v) + 0.01 for v in fm.offsets_m.values()))
print(before, [len(k.signatures) for k in loops])
"""
    import json
    line = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    before, after = json.loads(line.replace("] [", "], [").join("[]"))
    assert min(before) >= 1 and after == before, (before, after)


@pytest.mark.parametrize("name", ["large-delrin-fresh", "small-steel-fresh", "capsule-steel-fresh",
                                  "clutter-20-large-delrin-fresh"])
@pytest.mark.parametrize("images", [False, True])
def test_the_exact_slope_is_the_derivative_of_the_signal(name, images):
    """sensor_frame_slope_v differentiates the compiled sums term by term: its signal is
    sensor_frame_signal_v's, and its slope a fine central difference of it (spheres, an
    ellipsoid's full tensor, many objects, with and without the surface and floor mirrors)."""
    fm = FieldModel(replace(load_scene(name), boundary_images=images))
    rel = np.random.default_rng(10).uniform(-0.12, 0.12, (200, 2))
    signal, slope = fm.sensor_frame_slope_v(rel)
    np.testing.assert_allclose(signal, fm.sensor_frame_signal_v(rel), rtol=1e-12, atol=1e-15)
    fd = central_slope(fm, rel)
    np.testing.assert_allclose(slope, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_a_scene_with_columns_has_no_exact_slope_and_the_output_slope_is_zero_at_a_rail():
    from electrolocation.twin.images import SceneModel
    assert FieldModel(load_scene("global-six-cylinders")).sensor_frame_slope_v(np.zeros((3, 2))) is None
    assert SceneModel(load_scene("global-six-cylinders")).value_and_slope(np.zeros((3, 2))) is None
    model = SceneModel(load_scene("large-steel-fresh"))
    rel = np.random.default_rng(11).uniform(-0.06, 0.06, (400, 2))
    ave, var, d = model.value_and_slope(rel)
    a_ref, v_ref = model(rel)
    np.testing.assert_allclose(ave, a_ref, rtol=1e-12, atol=1e-15)       # the same sums, in another order
    np.testing.assert_array_equal(var, v_ref)
    rail = model.scene.amplifier.rail_v
    at_rail = np.abs(ave) >= rail
    assert at_rail.any() and (~at_rail).any()
    assert np.all(d[at_rail] == 0.0)
    _, slope = model._field.sensor_frame_slope_v(rel)
    np.testing.assert_allclose(d[~at_rail], model.scene.amplifier.gain * slope[~at_rail], rtol=1e-15)
