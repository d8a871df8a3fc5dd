"""Reading a recording (``.rrd``) back into plain Python, with rerun-sdk 0.41's public reader.

rerun-sdk 0.41 has no ``rerun.dataframe``; its file reader is ``rerun.chunk.RrdReader``, whose
chunks convert to Arrow record batches. :func:`read_rrd` gathers them per entity path (the paths
of the README's "Entity paths" table) into rows on the ``step`` and ``sim_time`` timelines::

    from electrolocation.lab.rrd import read_rrd

    rec = read_rrd("run.rrd")                     # electrolocate locate SCENE --rrd run.rrd
    spread = rec.column("belief/spread_mm", "Scalars:scalars")    # one [value] per update
    rec.steps("belief/spread_mm")                 # their steps: 0 (the prior), 1, 2, ...
    rec.static["image/ave"]["Tensor:data"]        # what was logged once (the scene, the image)

Values are what Arrow's ``to_pylist`` gives: a Scalars row is ``[value]``, a Points2D row a list of
``[x, y]``. A file that was never finished (no footer index: the writer was killed) is refused
with :class:`IncompleteRecording`, unless ``complete=False``; a missing file raises
``FileNotFoundError``, and a file that is no recording at all :class:`NotARecording`.
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class IncompleteRecording(ValueError):
    """The file has no RRD footer: its writer never finished it."""


class NotARecording(ValueError):
    """The file is not a rerun recording (it does not start with the RRD magic bytes)."""


_RRD_MAGIC = b"RRF"         # how every .rrd file starts (rerun-sdk 0.41 writes "RRF2"; the digit is the version)


@dataclass
class Row:
    step: int | None               # the ``step`` timeline (None if the row is not on it)
    sim_time_s: float | None       # the ``sim_time`` timeline [s]
    values: dict                   # component ("Points2D:positions") -> Python value (None if absent)


@dataclass
class Recording:
    static: dict = field(default_factory=lambda: defaultdict(dict))      # entity -> {component: value}
    rows: dict = field(default_factory=lambda: defaultdict(list))        # entity -> [Row], in log order
    n_blueprints: int = 0

    def entities(self) -> set[str]:
        return set(self.static) | set(self.rows)

    def column(self, entity: str, component: str) -> list:
        """One component's values of an entity, row by row."""
        return [r.values.get(component) for r in self.rows[entity]]

    def steps(self, entity: str) -> np.ndarray:
        """The ``step`` of each of an entity's rows."""
        return np.array([r.step for r in self.rows[entity]])


def _reader(path, complete: bool = True):
    """A reader for a complete file: rerun only warns about a file without its footer index
    (one that was never finished); here that is an error, unless ``complete=False`` (a file
    rerun writes without one, as a server's ``--save`` does)."""

    from rerun import bindings
    from rerun.chunk import RrdReader
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such recording file" + (" (a folder)" if p.is_dir() else ""))
    with p.open("rb") as fh:
        if fh.read(len(_RRD_MAGIC)) != _RRD_MAGIC:
            raise NotARecording(f"{path}: not a rerun recording (.rrd)")
    if not complete:
        return RrdReader(str(path))
    if not bindings.check_for_rrd_footer(str(path)):
        raise IncompleteRecording(f"{path}: no RRD footer: the recording was not finished")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return RrdReader(str(path))


def read_rrd(path, *, complete: bool = True) -> Recording:
    """Every entity's static values and timed rows in the recording at ``path``."""
    import pyarrow as pa
    reader = _reader(path, complete)
    out = Recording(n_blueprints=len(reader.blueprints()))
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        entity = chunk.entity_path.lstrip("/")
        comps = [n for n in rb.schema.names if ":" in n]
        values = {n: rb.column(n).to_pylist() for n in comps}
        if chunk.is_static:
            for n in comps:
                out.static[entity][n] = values[n][-1]
            continue
        steps = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * rb.num_rows
        if "sim_time" in rb.schema.names:
            sims = [None if v is None else v / 1e9 for v in rb.column("sim_time").cast(pa.int64()).to_pylist()]
        else:
            sims = [None] * rb.num_rows
        for i in range(rb.num_rows):
            out.rows[entity].append(Row(steps[i], sims[i], {n: values[n][i] for n in comps}))
    return out


def read_blueprint(path, *, complete: bool = True) -> dict:
    """The file's (single) blueprint: {entity: {component: value}} at the last ``blueprint``
    time each entity was written, with the timelines each entity was written on under
    ``"timelines"``."""
    reader = _reader(path, complete)
    (store,) = reader.blueprints()
    out: dict = defaultdict(dict)
    for chunk in reader.stream(store=store):
        rb = chunk.to_record_batch()
        entity = chunk.entity_path.lstrip("/")
        for n in rb.schema.names:
            if ":" in n:
                out[entity][n] = rb.column(n).to_pylist()[-1]
        out[entity].setdefault("timelines", set()).update(chunk.timeline_names)
    return dict(out)
