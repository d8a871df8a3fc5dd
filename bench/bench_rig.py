"""Virtual-rig figures.

1. Overhead: one sense-move step (a 10 mm move and 10 readings) through the GRBL and sensor-board
   protocols over pseudo-terminals, against the same step on the model backend directly (the virtual
   devices add no motion time of their own, so the difference is the clients' protocol cost:
   send-and-wait, G4 P0, ? polling, checksummed readings).
2. Firmware pacing (``--realtime``): a homing cycle and a 10 mm move at F3000, against the figures
   GRBL 1.1h's own source gives for the simulator's settings ($24=25, $25=500 mm/min, $26=250 ms,
   $27=1 mm, $120=$121=500 mm/s^2, $1=25 ms), worked out in closed form here:
   * a rest-to-rest move of L mm at v mm/s: L/v + v/a (2 sqrt(L/a) if it never reaches v);
     10 mm at 50 mm/s: 0.300 s of motion, then the $1 = 25 ms step-idle delay before the dwell's ok;
   * homing one XY cycle from D mm (the farther axis) off the switches: the seek D/v_seek + v_seek/2a
     (it stops dead at the switch), pull-off 1 mm at the seek rate, locate 1 mm at the locate rate,
     pull-off again, four debounces, and $1 at the end: D/8.333 + 3.70 s.

Prints medians of several runs and the ratio to the computed figure.

    python bench/bench_rig.py [--repeats 5] [--steps 20] [--moves 7] [--homings 2] [--home-distance-mm 150]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from electrolocation.hardware.link import LineLink
from electrolocation.hardware.rig import RigBackend
from electrolocation.hardware.virtual import VIRTUAL_FRAME, VirtualRig
from electrolocation.models.scene import load_scene
from electrolocation.twin.model_backend import ModelBackend


def steps(backend, n: int, rng: np.random.Generator) -> float:
    t = time.perf_counter()
    for _ in range(n):
        c = backend.position()
        target = np.clip(c + rng.uniform(-0.010, 0.010, 2), -0.045, 0.045)
        backend.move_to(target)
        backend.measure(10)
    return (time.perf_counter() - t) / n


def move_s(length_mm: float, v_mm_s: float, a_mm_s2: float) -> float:
    """GRBL's rest-to-rest block (planner.c + stepper.c), closed form."""
    return 2 * math.sqrt(length_mm / a_mm_s2) if length_mm <= v_mm_s ** 2 / a_mm_s2 else length_mm / v_mm_s + v_mm_s / a_mm_s2


def homing_s(distance_mm: float, s: dict) -> float:
    """limits_go_home for one XY cycle (both axes alike), closed form, plus $1 before the ok."""
    a, vs, vl, p = s[120], s[25] / 60, s[24] / 60, s[27]

    def reach(d, v):                     # from rest to d, stopping dead there (a switch)
        return math.sqrt(2 * d / a) if d <= v * v / (2 * a) else v / a + (d - v * v / (2 * a)) / v
    return (reach(distance_mm, vs) + move_s(p, vs, a) + reach(p, vl) + move_s(p, vs, a)
            + 4 * s[26] / 1000 + s[1] / 1000)


def overhead(args, scene) -> None:
    direct = ModelBackend(scene, np.random.default_rng(0))
    behind = ModelBackend(scene, np.random.default_rng(0))
    with VirtualRig(behind, gain=scene.amplifier.gain) as vr:
        rig = RigBackend(vr.config(), scene=scene)
        try:
            d = [steps(direct, args.steps, np.random.default_rng(i)) for i in range(args.repeats)]
            r = [steps(rig, args.steps, np.random.default_rng(i)) for i in range(args.repeats)]
        finally:
            rig.close()
    md, mr = statistics.median(d), statistics.median(r)
    print(f"direct model backend: {md * 1e3:8.3f} ms per step (median of {args.repeats} x {args.steps})")
    print(f"through virtual rig:  {mr * 1e3:8.3f} ms per step")
    print(f"serial overhead:      {(mr - md) * 1e3:8.3f} ms per step; ratio {mr / md:.1f}x")


def realtime(args, scene) -> None:
    # The carriage starts home_distance_mm off both switches (machine x = y = -D): homing's seek is D.
    d_mm = args.home_distance_mm
    start = VIRTUAL_FRAME.to_tank_m([-d_mm, -d_mm])
    be = ModelBackend(scene, np.random.default_rng(0), start_xy_m=start, limits=scene.tank_box)
    with VirtualRig(be, gain=scene.amplifier.gain, realtime=True) as vr:
        s = vr.grbl.settings
        rig = RigBackend(vr.config(home=False, unlock=True), scene=scene, limits=scene.tank_box)
        g = rig.gantry
        try:
            homings = []
            for i in range(args.homings):
                if i:
                    g.move_to(-d_mm, -d_mm, feed_mm_per_min=3000)
                t = time.perf_counter()
                g.home()
                homings.append(time.perf_counter() - t)
            g.move_to(-400.0, -400.0, feed_mm_per_min=3000)
            client, controller = [], []
            for i in range(args.moves):
                x = -400.0 + 10.0 * ((i + 1) % 2)
                t = time.perf_counter()
                g.move_to(x, -400.0, feed_mm_per_min=3000)
                client.append(time.perf_counter() - t)
            g.close()                                   # the same port, raw: G1 and G4 P0 back to back
            port = LineLink(vr.gantry_path, name="gantry controller")
            try:
                for i in range(args.moves):
                    x = -400.0 + 10.0 * ((i + 1) % 2)
                    t = time.perf_counter()
                    port.write(f"G53 G1 X{x:.3f} Y-400 F3000\nG4 P0\n".encode())
                    oks = 0
                    while oks < 2:                      # the move's ok, then the dwell's, once motion ended
                        line = port.read_line(5.0)
                        if line is None:
                            raise RuntimeError("no ok from the virtual controller")
                        oks += line == b"ok"
                    controller.append(time.perf_counter() - t)
            finally:
                port.close()
        finally:
            rig.close()
    home_ref = homing_s(d_mm, s)
    move_ref = move_s(10.0, 3000 / 60, s[120]) + s[1] / 1000
    mh, mc, mm = statistics.median(homings), statistics.median(controller), statistics.median(client)
    print(f"homing from {d_mm:g} mm (--realtime): {mh:7.3f} s median of {len(homings)}; firmware "
          f"(limits.c) {home_ref:.3f} s = D/8.333 + {home_ref - d_mm / (s[25] / 60):.3f} s; ratio {mh / home_ref:.3f}")
    print(f"10 mm at F3000, controller (G1 + G4 P0 to the dwell's ok): {mc:6.3f} s median of {len(controller)}; "
          f"firmware 0.300 s motion + {s[1] / 1000:.3f} s $1 = {move_ref:.3f} s; ratio {mc / move_ref:.3f}")
    print(f"10 mm at F3000, client move_to (with its ? polling and the position read): {mm:6.3f} s median; "
          f"{mm - move_ref:+.3f} s over the firmware's motion")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--moves", type=int, default=7, help="10 mm moves timed in --realtime")
    ap.add_argument("--homings", type=int, default=2, help="homing cycles timed in --realtime")
    ap.add_argument("--home-distance-mm", type=float, default=150.0,
                    help="how far the carriage starts from the switches (the seek's length)")
    ap.add_argument("--no-realtime", action="store_true", help="only the protocol overhead")
    args = ap.parse_args()
    scene = load_scene("small-delrin-fresh")
    overhead(args, scene)
    if not args.no_realtime:
        realtime(args, scene)


if __name__ == "__main__":
    main()
