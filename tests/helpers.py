"""The tests' shared pieces: small inline scenes, the CLI runners (``cli`` in this process, ``run_cli``
in a child process), the fake rig (``serve_grbl`` / ``served``, ``spawn_virtual_rig``) and the
synthetic electric image (``synthetic_image``)."""

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from electrolocation.estimator.image import ElectricImage
from electrolocation.models.scene import Box, parse_scene

ROOT = Path(__file__).resolve().parents[1]      # the repository
CLI = [sys.executable, "-m", "electrolocation.lab.cli"]     # electrolocate, as a child process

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
    """A factory of (simulator, pseudo-terminal device, client) triples from ``serve(**kw)``
    (:func:`serve_grbl` for a gantry), all closed on exit (client first, then the device)."""
    made = []

    def make(**kw):
        sim, dev, client = serve(**kw)
        made.append((dev, client))
        return sim, dev, client

    try:
        yield make
    finally:
        for dev, client in made:
            if client is not None:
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


def central_slope(fm, rel, h: float = 1e-6) -> np.ndarray:
    """(N, 2) central differences of ``fm.sensor_frame_signal_v`` at the sensor-frame points ``rel``
    along x and y (step ``h`` m): the independent reference the field's analytic slopes are held to."""
    return np.column_stack([(fm.sensor_frame_signal_v(rel + d) - fm.sensor_frame_signal_v(rel - d)) / (2 * h)
                            for d in (np.array([h, 0.0]), np.array([0.0, h]))])


def cli(capsys, *argv):
    """Run ``electrolocate argv`` in this process: (exit status, stdout, stderr). ``capsys=None`` (a
    module- or session-scoped fixture, which has no capsys): the same streams caught by swapping
    ``sys.stdout`` and ``sys.stderr``, as capsys does."""
    if capsys is not None:
        code = _main(argv)
        out, err = capsys.readouterr()
        return code, out, err
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = _main(argv)
    return code, out.getvalue(), err.getvalue()


def _main(argv):
    from electrolocation.lab.cli import main
    try:
        return main(list(argv))
    except SystemExit as exc:          # argparse: usage errors and --help
        return exc.code


def run_cli(*args, check=False, timeout=300, **kw) -> subprocess.CompletedProcess:
    """Run ``electrolocate ARGS`` in a child process, as a user would (``python -m
    electrolocation.lab.cli``): the CompletedProcess, its stdout and stderr as text. ``check``: an
    AssertionError naming the exit status and both outputs unless it exits 0. ``kw`` go to
    ``subprocess.run`` (``env``, ``cwd``, ``input``). The timeout only bounds a run that does end
    (generous, for a loaded machine), like PATIENT_S below."""
    p = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"exit {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


def synthetic_image(ave, axis, *, sd_v=None, var_v=None, **kw) -> ElectricImage:
    """The tests' one hand-made electric image: the square grid ``axis`` x ``axis`` (sensor frame, m),
    ``ave`` the mean (an array on the grid, or a function of the grid's ``(gx, gy)``, ``meshgrid``
    with ``indexing="ij"``) and a uniform variance, ``sd_v ** 2`` or ``var_v``; ``kw`` (``rail_v``,
    ``var_floor_frac``, ``depth_layers``, ...) go to ElectricImage."""
    axis = np.asarray(axis, float)
    if callable(ave):
        gx, gy = np.meshgrid(axis, axis, indexing="ij")
        ave = ave(gx, gy)
    ave = np.asarray(ave, float)
    if (sd_v is None) == (var_v is None):
        raise ValueError("give one of sd_v or var_v")
    var = np.full(ave.shape, sd_v ** 2 if var_v is None else var_v)
    return ElectricImage(axis, axis.copy(), ave, var, **kw)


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


def _grbl_frame():
    from electrolocation.hardware.config import MachineFrame
    return MachineFrame(origin_mm=(-200.0, -150.0), sign=(1, -1))


def _grbl_soft():
    from electrolocation.hardware.grbl import SoftLimits
    return SoftLimits(-399.0, -1.0, -399.0, -1.0)


GRBL_FRAME = _grbl_frame()        # the tank origin at machine (-200, -150) mm, tank +y along machine -y
GRBL_SOFT = _grbl_soft()          # soft limits inside the virtual controller's 400 mm travel


# --- the virtual rig's devices, for tests that are not about a timeout --------------------------------

# Every client timeout a test does not test, set to what a loaded machine needs. A simulated device
# is a thread (in this process, or in a `virtual-rig` child) that has to be scheduled before it
# answers; with both cores busy and a dozen runnable processes that can take well over a second.
# These values only bound a wait for a reply that does come, so they cost nothing when the machine
# is idle; a test of a timeout (a device that does not answer) sets its own, short one.
PATIENT_S = 15.0
PATIENT_GRBL = dict(status_timeout_s=0.5, reply_timeout_s=PATIENT_S, boot_timeout_s=5.0)
PATIENT = dict(PATIENT_GRBL, board_timeout_s=PATIENT_S)     # a rig config's (RigConfig) names


def wait_until_ready(ports: dict, timeout_s: float = 60.0) -> None:
    """Block until each device of a `virtual-rig` answers on its port: the board an ``ID``, the gantry
    a ``?`` (answered in any state but homing and a critical alarm, and it changes nothing). Its
    readiness made explicit: a child process still being scheduled on a loaded machine answers late,
    and the first reply a test then waits for must not be the one that times out."""
    import time

    from electrolocation.hardware.board import BoardClient
    from electrolocation.hardware.grbl_protocol import STATUS_QUERY
    end = time.monotonic() + timeout_s
    if "board" in ports:
        board = BoardClient(ports["board"], timeout_s=timeout_s)
        try:
            board.connect()
        finally:
            board.close()
    if "gantry" in ports:
        port = RawPort(ports["gantry"])
        try:
            while time.monotonic() < end:
                port.send(STATUS_QUERY)
                if any(text.startswith("<") for _, text in port.lines(1.0, lambda t: t.startswith("<"))):
                    return
            raise AssertionError(f"the virtual gantry on {ports['gantry']} did not answer '?' in {timeout_s:g} s")
        finally:
            port.close()


def spawn_virtual_rig(*args: str, timeout_s: float = 120.0):
    """Start ``electrolocate virtual-rig ARGS`` in a child process; return (process, ports, printed
    lines) once it has printed its ports and "serving" and each device answers (``wait_until_ready``).
    ``ports``: {"gantry": path, "board": path, "config": path} as printed. The caller stops it."""
    import threading

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([*CLI, "virtual-rig", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    printed: list[str] = []
    done = threading.Event()

    def read():                          # readline blocks: read in a thread, wait with a deadline here
        for line in p.stdout:
            printed.append(line.rstrip("\n"))
            if line.startswith("serving"):
                break
        done.set()

    threading.Thread(target=read, daemon=True).start()
    if not done.wait(timeout_s) or not printed or not printed[-1].startswith("serving"):
        p.kill()
        out, err = p.communicate(timeout=10)
        raise AssertionError(f"virtual-rig {' '.join(args)} did not start (exit {p.returncode}): "
                             f"printed {printed!r}; stderr: {err.strip()!r}")
    ports = {}
    for line in printed[:-1]:
        key, sep, value = line.partition(": ")
        if sep and key in ("gantry", "board", "config"):
            ports[key] = value.split(" (")[0].strip()
    try:
        wait_until_ready({k: v for k, v in ports.items() if k in ("gantry", "board")})
    except BaseException:
        p.kill()
        p.wait(10)
        raise
    return p, ports, printed


def serve_grbl(quirks=None, settings=None, wco_mm=(0.0, 0.0, 0.0), homed=True, soft=None, frame=None,
               backend=None, *, client=True, name="gantry", prepare=None, **client_kw):
    """The tests' one fake gantry: the virtual GRBL (``GrblSim`` in front of a :class:`Carriage`, or
    ``backend``, through ``frame``, default GRBL_FRAME) on a pseudo-terminal, and a ``GrblClient`` for it
    with the PATIENT timeouts (``client_kw`` overrides them; nothing is connected yet): (sim, device,
    client). ``client=False``: no client, (sim, device, None), for a test that speaks to the port itself
    (``RawPort(device.path)``). ``prepare(sim)`` runs before the device serves the simulator (to wrap its
    ``receive`` or ``gstate.out``). Use it through :func:`served`, which closes them."""
    from electrolocation.hardware.grbl import GrblClient
    from electrolocation.hardware.grbl_sim import GrblSim
    from electrolocation.hardware.virtual import PtyDevice
    sim = GrblSim(backend if backend is not None else Carriage(), frame if frame is not None else GRBL_FRAME,
                  quirks=quirks, settings=settings, wco_mm=wco_mm, homed=homed)
    if prepare is not None:
        prepare(sim)
    dev = PtyDevice(sim, name=name)
    if not client:
        return sim, dev, None
    kw = dict(PATIENT_GRBL, status_retries=3, poll_s=0.01, move_margin_s=2.0)
    kw.update(client_kw)
    made = GrblClient(dev.path, soft_limits=soft if soft is not None else GRBL_SOFT, **kw)
    return sim, dev, made


def wait_for(pred, timeout_s: float = 30.0, every_s: float = 0.005) -> bool:
    """Poll ``pred()`` until it is true (True) or ``timeout_s`` has passed (False). The timeout only
    bounds a wait for something that does happen: generous, for a loaded machine."""
    import time
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(every_s)
    return bool(pred())


@pytest.fixture
def no_work(monkeypatch):
    """Fails the test if a survey, a localisation, a map or a table starts."""
    import electrolocation.estimator.loop as loop
    import electrolocation.estimator.survey as survey
    import electrolocation.lab.executors as executors
    import electrolocation.lab.experiments as experiments
    import electrolocation.lab.mapping as mapping
    import electrolocation.lab.sweep as sweep     # imported here, so it binds the real run_keyed first
    import electrolocation.lab.trial as trial

    def refuse(*a, **k):
        raise AssertionError("work started before the input was checked")
    monkeypatch.setattr(survey, "record_image", refuse)
    monkeypatch.setattr(loop, "localise", refuse)
    monkeypatch.setattr(trial, "localise", refuse)        # where run_trial looks it up
    monkeypatch.setattr(executors, "run_keyed", refuse)
    monkeypatch.setattr(experiments, "run_keyed", refuse)
    monkeypatch.setattr(sweep, "run_keyed", refuse)
    monkeypatch.setattr(mapping, "run_map", refuse)
