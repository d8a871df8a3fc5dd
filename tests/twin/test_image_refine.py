"""The electric image refined with the field model's shape (twin.images.refined, --image-step)."""

from dataclasses import replace

import numpy as np
import pytest

from electrolocation.models.scene import load_scene
from electrolocation.twin.images import (SceneModel, model_gain_images, model_image, refined, refined_all,
                                         with_depth_layers)
from electrolocation.twin.realism import placed

from tests.helpers import make_scene, sphere


def plane(x, y):
    """A smooth difference between a recording and the model: an offset and a tilt [V]."""
    return 0.2 + 8.0 * x - 5.0 * y


def test_a_model_image_refines_to_the_model_image_at_the_finer_step():
    """The model's own image differs from the model by nothing, so its refinement is the model's
    image on the fine grid, rails included; every gain's image with its own gain's model."""
    scene = load_scene("small-steel-fresh")
    coarse, fine = model_image(scene), model_image(scene, step_m=1e-3)
    assert np.any(np.abs(coarse.ave_v) >= scene.amplifier.rail_v)          # the case has rails
    got = refined(coarse, 1e-3)
    assert np.allclose(got.x_m, fine.x_m, rtol=0, atol=1e-15) and np.allclose(got.y_m, fine.y_m, rtol=0, atol=1e-15)
    assert np.allclose(got.ave_v, fine.ave_v, rtol=0, atol=1e-12)
    assert np.allclose(got.var_v, fine.var_v, rtol=1e-12, atol=0)
    gains = (scene.amplifier.gain, 0.1 * scene.amplifier.gain)
    both = refined_all(model_gain_images(scene, gains), 1e-3)
    for im, want in zip(both.images, model_gain_images(scene, gains, step_m=1e-3).images):
        assert np.allclose(im.ave_v, want.ave_v, rtol=0, atol=1e-12)
    assert both.gains == gains


def test_a_difference_linear_in_x_and_y_is_carried_exactly():
    """A recording that differs from the model by a plane (an offset and a tilt) refines to the
    model plus that plane on every fine cell: bilinear interpolation is exact for a plane. The
    variance, a plane too, the same. A step that does not divide the grid's gives cells at most
    that far apart over the same extent."""
    scene = make_scene(sphere(d=20.0, material="delrin"), gain=2e4)
    base = model_image(scene)
    assert np.abs(base.ave_v).max() < 0.5 * scene.amplifier.rail_v        # no rail anywhere
    gx, gy = np.meshgrid(base.x_m, base.y_m, indexing="ij")
    var = 1e-4 * (1.0 + 10.0 * (gx + 0.1))
    rec = replace(base, ave_v=base.ave_v + plane(gx, gy), var_v=var)
    got = refined(rec, 1.5e-3)
    assert got.x_m[0] == base.x_m[0] and got.x_m[-1] == base.x_m[-1]
    assert np.allclose(np.diff(got.x_m), 4e-3 / 3, rtol=1e-9, atol=0)
    fx, fy = np.meshgrid(got.x_m, got.y_m, indexing="ij")
    want = SceneModel(scene)(np.column_stack([fx.ravel(), fy.ravel()]))[0].reshape(fx.shape) + plane(fx, fy)
    assert np.allclose(got.ave_v, want, rtol=0, atol=1e-9)
    assert np.allclose(got.var_v, 1e-4 * (1.0 + 10.0 * (fx + 0.1)), rtol=1e-12, atol=0)


def test_a_cell_at_a_rail_takes_its_nearest_in_range_cells_difference():
    """A recording 0.3 V above the model, clipped at the rails: a rail cell says only that the reading
    is beyond the rail, so the difference (0.3 V on every cell in range) is continued into the
    rail cells, and the refinement is the model plus 0.3 V, clipped, on every fine cell. The
    difference taken at face value at a rail cell (the rail minus the model's reading beyond it)
    would pull the cells beside it off by volts."""
    scene = load_scene("small-steel-fresh")
    rail = scene.amplifier.rail_v
    model = SceneModel(scene, linear=True)            # the unclipped reading, gain * s
    base = model_image(scene)
    gx, gy = np.meshgrid(base.x_m, base.y_m, indexing="ij")
    unclipped = model(np.column_stack([gx.ravel(), gy.ravel()]))[0].reshape(gx.shape)
    rec = replace(base, ave_v=np.clip(unclipped + 0.3, -rail, rail))
    assert np.mean(np.abs(rec.ave_v) >= rail) > 0.05                     # many rail cells
    got = refined(rec, 1e-3)
    fx, fy = np.meshgrid(got.x_m, got.y_m, indexing="ij")
    fine = model(np.column_stack([fx.ravel(), fy.ravel()]))[0].reshape(fx.shape)
    assert np.allclose(got.ave_v, np.clip(fine + 0.3, -rail, rail), rtol=0, atol=1e-9)


def test_a_recording_keeps_its_own_readings_on_its_cells():
    """A noisy recording (10 simulated readings a cell, rails included) refined to any step: each
    cell is split evenly into steps of at most that (3 mm on a 4 mm grid: 2 mm), so the recorded
    cells stay on the grid, and on them the refined image reads what was recorded, a rail cell
    its rail (its nearest in-range difference alone could pull it off the rail)."""
    scene = load_scene("small-steel-fresh")
    rec = model_image(scene, n_readings=10, rng=np.random.default_rng(5), off_grid="baseline")
    assert np.sum(np.abs(rec.ave_v) >= scene.amplifier.rail_v) > 10
    for step, want in ((3e-3, 2e-3), (1e-3, 1e-3), (4e-3, 4e-3), (1.5e-3, 4e-3 / 3)):
        got = refined(rec, step)
        k = int(round(4e-3 / want))
        assert np.allclose(np.diff(got.x_m), want, rtol=1e-9, atol=0) and np.allclose(np.diff(got.y_m), want, rtol=1e-9, atol=0)
        assert np.allclose(got.x_m[::k], rec.x_m, rtol=0, atol=1e-15)
        assert np.allclose(got.ave_v[::k, ::k], rec.ave_v, rtol=0, atol=1e-12), step
        assert np.allclose(got.var_v[::k, ::k], rec.var_v, rtol=1e-12, atol=1e-15)
    # a recording with the target 1 mm higher than the model has it: some rail cells' nearest
    # in-range difference would put them below the rail
    moved = replace(model_image(placed(scene, (0.0, 0.0, 1e-3)), off_grid="baseline"), scene_text=scene.to_toml())
    got = refined(moved, 1e-3)
    assert np.allclose(got.ave_v[::4, ::4], moved.ave_v, rtol=0, atol=1e-12)


def test_every_gain_is_refined_with_its_own_gains_model_when_the_files_name_no_scene():
    """Images that name no scene take the run's, at each image's own gain."""
    from electrolocation.estimator.image import GainImages
    scene = load_scene("large-steel-salt")
    gains = (scene.amplifier.gain, 0.1 * scene.amplifier.gain)
    bare = model_gain_images(scene, gains, off_grid="baseline")
    bare = GainImages(bare.gains, tuple(replace(im, scene_text="") for im in bare.images))
    got = refined_all(bare, 1e-3, scene=scene)
    for im, want in zip(got.images, model_gain_images(scene, gains, step_m=1e-3).images):
        assert np.allclose(im.ave_v, want.ave_v, rtol=0, atol=1e-12)


@pytest.mark.parametrize("condition", ["small-steel-fresh", "small-delrin-salt"])
def test_between_cells_a_refined_recording_is_nearer_the_truth(condition):
    """A recording made with the target 1 mm higher than the model has it (the image's steep lobes
    grow): between the recorded cells, the refined image is nearer the moved scene's own field
    (evaluated directly) than straight lines between the cells are, by half at least."""
    scene = load_scene(condition)
    moved = placed(scene, (0.0, 0.0, 1e-3))
    rec = replace(model_image(moved, off_grid="baseline"), scene_text=scene.to_toml())      # taken as the nominal's
    got = refined(rec, 1e-3)
    half = 0.95 * scene.image_grid.half_width_m
    pts = np.random.default_rng(3).uniform(-half, half, (4000, 2))
    truth = SceneModel(moved)(pts)[0]
    inside = np.abs(truth) < scene.amplifier.rail_v - 0.1
    rms = {name: float(np.sqrt(np.mean((im.lookup(pts)[0] - truth)[inside] ** 2)))
           for name, im in (("straight", rec), ("refined", got))}
    assert rms["refined"] < 0.5 * rms["straight"], rms


def test_the_height_layers_are_built_on_the_refined_grid():
    """Layers attached after the refinement are the moved scene's model image at the fine step."""
    scene = load_scene("large-delrin-fresh")
    layered = with_depth_layers(refined(model_image(scene), 1e-3), 1e-3)
    k = int(np.argmin(np.abs(layered.depth_layers.dz_m - 1e-3)))
    assert layered.depth_layers.dz_m[k] == pytest.approx(1e-3)
    up = layered.depth_layers.images[k]
    want = model_image(placed(scene, (0.0, 0.0, 1e-3)), step_m=1e-3)
    assert up.ave_v.shape == want.ave_v.shape and np.allclose(up.ave_v, want.ave_v, rtol=0, atol=1e-9)


def test_bad_steps_and_grids_are_refused():
    scene = load_scene("large-delrin-fresh")
    im = model_image(scene)
    with pytest.raises(ValueError, match="coarser than the grid of the image"):
        refined(im, 8e-3)
    for bad in (0.1e-3, 0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match=">= 0.25 mm"):
            refined(im, bad)
    uneven = replace(im, x_m=np.concatenate([im.x_m[:-1], [im.x_m[-1] + 1e-3]]))
    with pytest.raises(ValueError, match="not evenly spaced along x"):
        refined(uneven, 1e-3)
    wide_y = replace(im, y_m=im.y_m * 2)                 # 4 mm along x, 8 mm along y: each axis even
    assert refined(wide_y, 2e-3).ave_v.shape == (61, 121)          # 31 cells of 4 mm, 31 of 8 mm, in 2 mm steps
    with pytest.raises(ValueError, match=r"coarser than the grid of the image \(4 mm\)"):
        refined(wide_y, 6e-3)
    with pytest.raises(ValueError, match="names no scene"):
        refined(replace(im, scene_text=""), 1e-3)
    assert refined(replace(im, scene_text=""), 1e-3, scene=scene).ave_v.shape == (121, 121)


def test_off_the_grid_the_refined_image_reads_the_field_model():
    """A recording reads 0 V off its grid (the baseline policy); the refined image reads the field
    model there, the gain times the field solver's signal directly, clipped at the rails. For the
    small steel sphere in salt water at its high gain (6e5) on the exact field that is -0.2 V at
    (30, 42) mm, past the 40 mm edge of the recording's 80 mm grid: not 0, so the check is not vacuous."""
    from electrolocation.twin.field import FieldModel
    scene = load_scene("small-steel-salt")
    rec = model_image(scene, off_grid="baseline")
    far = np.array([[0.03, 0.042], [-0.045, 0.002], [0.06, -0.06]])
    assert np.all(np.abs(far).max(axis=1) > rec.x_m[-1])                   # off the recording's grid
    assert np.array_equal(rec.lookup(far)[0], np.zeros(3))
    got, var = refined(rec, 1e-3).lookup(far)
    want = np.clip(scene.amplifier.gain * FieldModel(scene).sensor_frame_signal_v(far),
                   -scene.amplifier.rail_v, scene.amplifier.rail_v)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert abs(got[0]) > 0.1
    assert np.all(var > 0)


def test_one_transform_takes_one_image_or_a_gain_images():
    """model_image(gains=), refined and with_depth_layers each take one image or a GainImages and give
    back the same kind; each image of a GainImages is transformed as it would be alone, and names the
    gain it was made at."""
    from electrolocation.estimator.image import GainImages
    from electrolocation.models.scene import parse_scene
    from electrolocation.twin import images
    scene = load_scene("small-steel-fresh")
    gains = (scene.amplifier.gain, scene.amplifier.gain / 10)
    both = model_image(scene, gains=gains)
    assert isinstance(both, GainImages) and both.gains == gains
    assert [parse_scene(im.scene_text).amplifier.gain for im in both.images] == list(gains)
    fine = refined(both, 2e-3)
    layered = with_depth_layers(both, 1e-3)
    assert isinstance(fine, GainImages) and isinstance(layered, GainImages)
    for one, f, lay in zip(both.images, fine.images, layered.images):
        np.testing.assert_array_equal(f.ave_v, refined(one, 2e-3).ave_v)
        alone = with_depth_layers(one, 1e-3).depth_layers
        np.testing.assert_array_equal(lay.depth_layers.dz_m, alone.dz_m)
        for a, b in zip(lay.depth_layers.images, alone.images):
            np.testing.assert_array_equal(a.ave_v, b.ave_v)
    assert images.refined_all is refined and images.with_depth_layers_all is with_depth_layers
    assert set(images.__all__) <= set(dir(images))
