"""[tank] side_walls: the tank's glass walls mirrored for the exact spheres' Eq. 1 term, each wall
image carrying its line of surface and floor images in the 2-D closed form (twin.sphere.wall_lines),
against a plain 3-D image sum written here (every wall image and every surface and floor image of
it, each a point), its slope against central differences, and the one-line refusals."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import SceneError, load_scene
from electrolocation.twin import field as field_mod
from electrolocation.twin import plugin as field_plugin
from electrolocation.twin import sphere
from electrolocation.twin.field import FieldModel
from tests.helpers import central_slope


def _brute_walls(fm, scene, carriage, cells, z_order=400):
    """The walls' share of Eq. 1's term by 3-D point images: the emitters' images under every wall
    map (whole cells, |k| <= cells) times every surface and floor map, their field at the centre, the
    dipole (scaled by the self-polarisation factors, tested in tests/twin/test_sphere_images.py) seen at the
    same images of the sensors; less the same without the walls."""
    a, c, d = scene.target.radius_m, np.array(scene.target.position_m), scene.water_depth_m
    chi = -sphere.coefficients(scene.target.conductivity_s_per_m, fm.sigma_w, a, n_max=1)[1]
    wx, wy = scene.tank_size_m
    zmaps = [(1.0, 2.0 * m * d) for m in range(-z_order // 2, z_order // 2 + 1)] + \
            [(-1.0, 2.0 * m * d) for m in range(-z_order // 2, z_order // 2)]
    zmaps = np.array(zmaps)

    def axis(w):
        return [(1.0, 2.0 * k * w) for k in range(-cells, cells + 1)] + [(-1.0, (2.0 * k + 1) * w) for k in range(-cells, cells + 1)]
    walls = [(ex, sx, ey, sy) for ex, sx in axis(wx) for ey, sy in axis(wy)]
    o = fm.offsets_m

    def images(p, wall_maps):
        out = []
        for ex, sx, ey, sy in wall_maps:
            q = np.empty((len(zmaps), 3))
            q[:, 0], q[:, 1] = ex * p[0] + sx, ey * p[1] + sy
            q[:, 2] = zmaps[:, 0] * p[2] + zmaps[:, 1]
            out.append(q)
        return np.concatenate(out)

    def reading(wall_maps):
        e = np.zeros(3)
        for src, sign in ((carriage + o["emitter_pos"], 1.0), (carriage + o["emitter_neg"], -1.0)):
            w = c - images(src, wall_maps)
            e += sign * fm.k * (w / np.linalg.norm(w, axis=1)[:, None] ** 3).sum(0)
        f_h, f_z = sphere.dipole_factors(-chi, a, sphere.image_coupling(fm._group, c[2]))
        p = chi * a ** 3 * e * [f_h, f_h, f_z]
        out = 0.0
        for q, s in ((carriage + o["sensor_a"], 1.0), (carriage + o["sensor_b"], -1.0)):
            v = images(q, wall_maps) - c
            out += s * ((v @ p) / np.linalg.norm(v, axis=1) ** 3).sum()
        return out
    return reading(walls) - reading([(1.0, 0.0, 1.0, 0.0)])


def test_walls_against_a_plain_3d_image_sum(monkeypatch):
    """Within 2e-3 of the walls' change (the 3-D sum's lines end at 200 reflections: a relative
    (R / L)^2 / 2 ~ 5e-4 for the farthest cell), and that change is over 3e-3 of the peak."""
    monkeypatch.setattr(field_mod, "WALL_CELLS", 1)
    sc = load_scene("large-steel-fresh")
    on, off = FieldModel(replace(sc, side_walls=True)), FieldModel(sc)
    grid = np.linspace(-0.05, 0.05, 11)
    xy = np.array([[x, y] for x in grid for y in grid])
    peak = np.max(np.abs(off.carriage_signal_v(xy)))
    got = on.carriage_signal_v(xy) - off.carriage_signal_v(xy)
    assert np.max(np.abs(got)) > 3e-3 * peak
    for i in (12, 40, 60, 77, 101):
        want = _brute_walls(on, sc, np.array([*xy[i], 0.0]), cells=1)
        assert got[i] == pytest.approx(want, rel=2e-3, abs=1e-6 * peak)


def test_walls_converge_in_the_cells():
    """Whole cells: 4 a side (the model) against 16 within 5e-5 of the peak (the tail falls like 1 / cells^2)."""
    sc = replace(load_scene("large-delrin-fresh"), side_walls=True)
    fm = FieldModel(sc)
    xy = np.random.default_rng(8).uniform(-0.06, 0.06, (50, 2))
    got = fm.carriage_signal_v(xy)
    fm._walls = sphere.wall_group(16, sc.tank_size_m)
    far = fm.carriage_signal_v(xy)
    assert np.max(np.abs(got - far)) < 5e-5 * np.max(np.abs(far))


def test_walls_numpy_reference_and_slope(monkeypatch):
    monkeypatch.setattr(sphere, "REL_TOL", 1e-13)
    monkeypatch.setattr(sphere, "ABS_TOL_NOISE", 0.0)
    fm = FieldModel(replace(load_scene("large-delrin-fresh"), side_walls=True))
    o = fm.offsets_m
    car = np.c_[np.random.default_rng(9).uniform(-0.05, 0.05, (8, 2)), np.zeros(8)]
    pts = np.stack([car + o["sensor_a"], car + o["sensor_b"]], 1)
    ref, fast = fm.perturbation(pts, car + o["emitter_pos"], car + o["emitter_neg"]), \
        fm.perturbation_fast(pts, car + o["emitter_pos"], car + o["emitter_neg"])
    assert np.max(np.abs(fast - ref)) <= 1e-12 * np.max(np.abs(ref))
    rel = np.random.default_rng(4).uniform(-0.05, 0.05, (20, 2))
    _, slope = fm.sensor_frame_slope_v(rel)
    fd = central_slope(fm, rel)
    for axis in (0, 1):
        cd = fd[:, axis]
        assert np.max(np.abs(slope[:, axis] - cd)) <= 1e-6 * np.max(np.abs(cd))


def test_walls_need_the_exact_model_and_the_mirrors():
    sc = load_scene("large-steel-fresh")
    for bad in (replace(sc, side_walls=True, boundary_images=False), replace(sc, side_walls=True, field_model="dipole")):
        with pytest.raises(SceneError, match="side_walls"):
            FieldModel(bad)


@pytest.mark.parametrize("name", ["large-steel-fresh", "small-delrin-salt"])
def test_the_plugin_reads_the_walls_as_the_callback(name):
    """The walls' images in C (twin/plugin/field_sensor.c's add_spheres), against the callback to
    1e-12 at poses where the walls move the reading (their term is over 1e-3 of it)."""
    from electrolocation.twin.sim import Twin
    sc = replace(load_scene(name), side_walls=True)
    ok, why = field_plugin.covers(sc)
    assert ok, why
    a, b = Twin(sc, sensor="plugin"), Twin(sc, sensor="callback")
    assert a.sensor_path == "plugin" and b.sensor_path == "callback"
    off = FieldModel(replace(sc, side_walls=False))
    try:
        for xy in ([0.004, 0.011], [0.012, -0.02], [0.03, 0.01], [-0.02, 0.045], [0.055, -0.05]):
            a.reset(np.array(xy))
            b.reset(np.array(xy))
            (sa, oa), (sb, ob) = a.sense(), b.sense()
            assert sa == pytest.approx(sb, rel=1e-12, abs=0.0) and oa == pytest.approx(ob, rel=1e-12, abs=0.0)
            without = off.carriage_signal_v(np.array([xy]))[0]
            assert abs(sa - without) > 1e-3 * abs(sa)
    finally:
        a.close()
        b.close()
