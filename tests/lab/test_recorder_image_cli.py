import numpy as np

from tests.helpers import cli
from tests.rrd_read import read_rrd


def test_image_recording_has_every_stop_and_the_image(capsys, tmp_path):
    npz, rrd = tmp_path / "img.npz", tmp_path / "img.rrd"
    code, _, err = cli(capsys, "image", "small-steel-fresh", "--out", str(npz), "--step-mm", "16", "--readings", "3",
                       "--backend", "model", "--rrd", str(rrd))
    assert code == 0, err
    z = np.load(npz)
    n = z["ave_v"].size
    rec = read_rrd(rrd)
    assert "image/ave" in rec.entities() and "image/var" in rec.entities()
    steps = rec.steps("sensor/volts")
    assert sorted(set(int(s) for s in steps)) == list(range(1, n + 1))
