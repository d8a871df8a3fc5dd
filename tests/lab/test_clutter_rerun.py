"""A scene of many objects in rerun: each group one batch per kind of shape (not one entity per
object), from the MuJoCo model and from the scene description alike."""

import numpy as np
import pytest

from tests.rrd_read import read_rrd
from electrolocation.lab.recording import RerunRecorder, open_recording
from electrolocation.models.scene import load_scene
from electrolocation.twin.backend import TwinBackend
from electrolocation.twin.model_backend import ModelBackend


@pytest.mark.parametrize("backend_cls", [TwinBackend, ModelBackend])
def test_a_group_is_logged_as_batches(tmp_path, backend_cls):
    scene = load_scene("clutter-20-large-delrin-fresh")
    backend = backend_cls(scene, np.random.default_rng(0))
    path = tmp_path / "c.rrd"
    rec = RerunRecorder(open_recording(rrd=path), owns_stream=True, live=False)
    rec.set_time(0, 0.0)
    rec.scene(scene, backend)
    rec.close()
    backend.close()
    r = read_rrd(path)
    stones = [o for o in scene.objects if o.group == "stone"]
    assert not any(e.startswith("world/objects/stone") for e in r.entities())
    assert "world/objects/target" in r.static             # the target keeps its own entity
    labels, centres = [], []
    for kind in ("ellipsoids", "spheres"):
        e = r.static.get(f"world/clutter/stone/{kind}")
        if e is not None:
            labels += list(e["Ellipsoids3D:labels"])
            centres += list(e["Ellipsoids3D:centers"])
    assert sorted(labels) == sorted(o.name for o in stones)
    want = {o.name: o.position_m for o in stones}
    for name, c in zip(labels, centres):
        np.testing.assert_allclose(c, want[name], atol=1e-6)
