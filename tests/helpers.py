"""Small inline scenes and device fixtures for tests."""

import contextlib

from electrolocation.models.scene import parse_scene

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
