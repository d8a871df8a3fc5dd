"""The columns' exact series (``[field] columns = "series"``, twin.column_series) on the six-column
map against its line dipoles, measured in the same run: the batch (N carriage poses: the six single
columns' series, then their interaction) and the twin's one-pose reading (``tips_signal_v``). Prints
the medians of several runs and each as a ratio to the line dipoles'.

    python bench/bench_column_series.py [--poses 2000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from electrolocation.models.scene import load_scene, parse_scene
from electrolocation.twin.field import FieldModel


def _median(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    line_scene = load_scene("global-six-cylinders")
    text = Path(line_scene.source).read_text(encoding="utf-8")
    t = time.perf_counter()
    series = FieldModel(parse_scene(text.replace('model = "exact"', 'model = "exact"\ncolumns = "series"', 1),
                                    source="six-series.toml"))
    setup = time.perf_counter() - t
    line = FieldModel(line_scene)
    xy = np.random.default_rng(0).uniform(-0.1, 0.1, (args.poses, 2))
    series.carriage_signal_v(xy[:2])                    # compile
    line.carriage_signal_v(xy[:2])
    tb_s = _median(lambda: series.carriage_signal_v(xy), args.repeats)
    tb_l = _median(lambda: line.carriage_signal_v(xy), args.repeats)
    tips = [np.ascontiguousarray(series._tip_offsets + np.r_[p, 0.0]) for p in xy[:50]]
    t1_s = _median(lambda: [series.tips_signal_v(t) for t in tips], args.repeats) / len(tips)
    t1_l = _median(lambda: [line.tips_signal_v(t) for t in tips], args.repeats) / len(tips)
    print(f"set-up (tables, the interaction's {series._series_interaction(series._series_centres[0]).n_modes} modes): "
          f"{setup:.2f} s")
    print(f"{args.poses} poses: series {tb_s:.3f} s, line dipoles {tb_l:.4f} s, ratio {tb_s / tb_l:.0f}")
    print(f"one reading: series {t1_s * 1e3:.2f} ms, line dipoles {t1_l * 1e3:.4f} ms, ratio {t1_s / t1_l:.0f}")


if __name__ == "__main__":
    main()
