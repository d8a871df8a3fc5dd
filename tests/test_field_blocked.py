"""The blocked field sum (twin.field.perturbation_blocked) against perturbation() itself: the same
numbers to rounding, for every shape, with and without the boundary images, with objects moved,
and on one thread or two."""

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import load_scene, parse_scene
from electrolocation.twin import field
from electrolocation.twin.field import FieldModel
from tests.test_clutter import HEAD, table


def _poses(fm, n, rng):
    xy = rng.uniform(-0.08, 0.08, (n, 2))
    c = np.column_stack([xy, np.zeros(n)])
    o = fm.offsets_m
    pts = np.stack([c + o["sensor_a"], c + o["sensor_b"]], axis=1)
    return pts, c + o["emitter_pos"], c + o["emitter_neg"]


@pytest.fixture(scope="module")
def mixed():
    """300 objects: spheres, ellipsoids in random orientation, cylinders; and a mesh target."""
    return parse_scene(HEAD + table(count=300, x_mm="[-150, 150]", y_mm="[-150, 150]"), source="mixed.toml")


@pytest.mark.parametrize("images", [False, True])
@pytest.mark.parametrize("threads", [1, 2])
def test_blocked_sum_is_the_direct_sum(mixed, monkeypatch, images, threads):
    from dataclasses import replace
    scene = replace(mixed, boundary_images=images)
    fm = FieldModel(scene)
    pts, ep, en = _poses(fm, 1500, np.random.default_rng(1))
    monkeypatch.setattr(field, "DIRECT_MAX_OBJECTS", 0)   # force blocks on this small case
    monkeypatch.setattr(field, "BLOCK_ELEMENTS", 4096)
    monkeypatch.setattr(field, "OBJECT_BLOCK", 64)
    monkeypatch.setattr(field, "FIELD_THREADS", threads)
    blocked = fm.perturbation_blocked(pts, ep, en)
    direct = fm.perturbation(pts, ep, en)
    scale = np.max(np.abs(direct))
    assert scale > 0 and np.max(np.abs(blocked - direct)) <= 1e-12 * scale
    # moved objects, one placement for all poses and one per pose
    rng = np.random.default_rng(2)
    moved = fm.centres_m + rng.normal(0, 0.002, fm.centres_m.shape) * [1, 1, 0]
    assert np.allclose(fm.perturbation_blocked(pts, ep, en, moved), fm.perturbation(pts, ep, en, moved),
                       rtol=0, atol=1e-12 * scale)
    per_pose = np.broadcast_to(moved, (len(pts),) + moved.shape)
    assert np.allclose(fm.perturbation_blocked(pts, ep, en, per_pose), fm.perturbation(pts, ep, en, per_pose),
                       rtol=0, atol=1e-12 * scale)


def test_the_paper_scenes_take_the_direct_path_unchanged():
    fm = FieldModel(load_scene("global-six-cylinders"))
    pts, ep, en = _poses(fm, 200, np.random.default_rng(0))
    assert np.array_equal(fm.perturbation_blocked(pts, ep, en), fm.perturbation(pts, ep, en))


def test_a_mesh_target_is_summed_by_its_tensor():
    fm = FieldModel(replace(load_scene("capsule-steel-fresh"), boundary_images=False))   # _solid_block: free space
    pts, ep, en = _poses(fm, 50, np.random.default_rng(0))
    direct = fm.perturbation(pts, ep, en)
    solid = field._solid_block(fm, pts, ep, en, fm.centres_m, field._Block(fm, np.arange(1), True))
    assert np.allclose(solid, direct, rtol=1e-12, atol=0)
