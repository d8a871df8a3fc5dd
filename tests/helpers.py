"""Small inline scenes and device fixtures for tests."""

import contextlib

import numpy as np
import pytest

from electrolocation.models.scene import Box, parse_scene

BASE = """
[scene]
name = "{name}"
task = "{task}"
[water]
conductivity_us_per_cm = {water}
depth_mm = 160
[tank]
boundary_images = {images}
[amplifier]
gain = {gain}
input_noise_uv = 0.3
output_noise_mv = 400
[workspace]
x_mm = [-60, 60]
y_mm = [-60, 60]
[image]
half_width_mm = 60
step_mm = 4
[imperfections]
enabled = {imperfect}
"""


def sphere(name="o", x=0.0, y=0.0, z=-75.0, d=20.0, material=None, cond=None):
    mat = f'material = "{material}"' if material else f"conductivity_us_per_cm = {cond}"
    return f"""
[[objects]]
name = "{name}"
shape = "sphere"
{mat}
diameter_mm = {d}
position_mm = [{x}, {y}, {z}]
"""


def cylinder(name="c", x=0.0, y=0.0, d=20.0, material=None, cond=None):
    mat = f'material = "{material}"' if material else f"conductivity_us_per_cm = {cond}"
    return f"""
[[objects]]
name = "{name}"
shape = "cylinder"
{mat}
diameter_mm = {d}
position_mm = [{x}, {y}]
"""


def make_scene(*objects, water=160, gain=5e4, images="false", task="target", name="t", imperfect=False):
    """A small scene; the ideal twin unless ``imperfect`` (the [imperfections] defaults)."""
    return parse_scene(BASE.format(name=name, water=water, gain=gain, images=images, task=task,
                                   imperfect="true" if imperfect else "false") + "".join(objects))


@contextlib.contextmanager
def served(serve):
    """A factory of (simulator, pseudo-terminal device, client) triples from ``serve(**kw)``,
    all closed on exit (client first, then the device)."""
    made = []

    def make(**kw):
        sim, dev, client = serve(**kw)
        made.append((dev, client))
        return sim, dev, client

    try:
        yield make
    finally:
        for dev, client in made:
            client.close()
            dev.close()


class RawPort:
    """The host end of a device's pseudo-terminal, with no client in between: bytes out, and the
    lines that come back with the time each arrived (``time.monotonic()``)."""

    def __init__(self, path: str):
        import serial
        self.ser = serial.serial_for_url(path, timeout=0.005)
        self._buf = b""
        self.got: list[tuple[float, str]] = []        # every line read so far

    def send(self, data: bytes) -> float:
        import time
        self.ser.write(data)
        self.ser.flush()
        return time.monotonic()

    def lines(self, timeout_s: float, until=None) -> list[tuple[float, str]]:
        """Lines (time, text without CR LF) until ``until(text)`` is true for one, or ``timeout_s``
        has passed; the matching line is included."""
        import time
        out = []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            chunk = self.ser.read(4096)
            if chunk:
                self._buf += chunk
            while b"\n" in self._buf:
                raw, self._buf = self._buf.split(b"\n", 1)
                item = (time.monotonic(), raw.rstrip(b"\r").decode("ascii", "replace"))
                out.append(item)
                self.got.append(item)
                if until is not None and until(item[1]):
                    return out
        return out

    def ask(self, data: bytes, until, timeout_s: float = 2.0) -> list[str]:
        """Send ``data`` and return the text of the lines up to the one ``until`` accepts."""
        self.send(data)
        return [text for _, text in self.lines(timeout_s, until)]

    def close(self) -> None:
        self.ser.close()


class Carriage:
    """A minimal backend for the simulated GRBL controller: the carriage goes where it is told,
    within +/-``half_width_m`` of the tank origin, and remembers every move."""

    def __init__(self, half_width_m: float = 0.1):
        h = float(half_width_m)
        self.limits = Box(-h, h, -h, h)
        self.xy = np.zeros(2)
        self.moves = []

    def position(self):
        return self.xy.copy()

    def move_to(self, xy):
        xy = np.asarray(xy, float)
        if not self.limits.contains(xy):
            raise ValueError("outside")
        self.xy = xy
        self.moves.append(xy.copy())
        return xy.copy()


def cli(capsys, *argv):
    """Run ``electrolocate argv`` in this process: (exit status, stdout, stderr)."""
    from electrolocation.lab.cli import main
    try:
        code = main(list(argv))
    except SystemExit as exc:          # argparse: usage errors and --help
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def rig_check(capsys, tmp_path, *argv):
    """``electrolocate rig-check RIG.toml argv`` against a virtual rig of small-delrin-fresh on the
    field model: (exit status, stdout, stderr)."""
    from electrolocation.hardware.virtual import VirtualRig
    from electrolocation.models.scene import load_scene
    from electrolocation.twin.model_backend import ModelBackend
    scene = load_scene("small-delrin-fresh")
    with VirtualRig(ModelBackend(scene, np.random.default_rng(0)), gain=scene.amplifier.gain) as vr:
        vr.write_config(tmp_path / "rig.toml")
        return cli(capsys, "rig-check", str(tmp_path / "rig.toml"), *argv)


def numpy_lookup_gradient_sq(image, rel):
    """``image.lookup_gradient_sq(rel)`` in plain numpy, the reference the compiled lookup is checked
    against bit for bit: the bilinear tables (the compiled loop, itself tested against scipy's
    interpolator), the off-grid policy by boolean indexing, the variance floor by np.maximum and the
    squared slope by np.where."""
    inside, tab = image._bilinear(rel)
    ave, var = tab[0].copy(), tab[1].copy()
    if image.off_grid == "model":
        ave[~inside], var[~inside] = image.off_grid_model(rel[~inside])
    else:
        ave, var = np.where(inside, ave, 0.0), np.where(inside, var, image.baseline_var_v2)
    return ave, np.maximum(var, image.var_floor_v2), np.where(inside, tab[2] ** 2 + tab[3] ** 2, 0.0)


@pytest.fixture
def no_work(monkeypatch):
    """Fails the test if a survey, a localisation, a map or a table starts."""
    import electrolocation.estimator.loop as loop
    import electrolocation.estimator.survey as survey
    import electrolocation.lab.executors as executors
    import electrolocation.lab.mapping as mapping
    import electrolocation.lab.sweep as sweep     # imported here, so it binds the real run_keyed first

    def refuse(*a, **k):
        raise AssertionError("work started before the input was checked")
    monkeypatch.setattr(survey, "record_image", refuse)
    monkeypatch.setattr(loop, "localise", refuse)
    monkeypatch.setattr(executors, "run_keyed", refuse)
    monkeypatch.setattr(sweep, "run_keyed", refuse)
    monkeypatch.setattr(mapping, "run_map", refuse)
