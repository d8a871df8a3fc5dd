"""What the sense-move loop reports as it runs, for a viewer or a log.

The loop calls these methods at fixed moments (see electrolocation.estimator.loop); a
recorder that wraps an ``rr.RecordingStream`` lives with the rerun code, and
:class:`NullRecorder` does nothing at no cost. Arguments are SI: positions in
metres (tank frame), covariances in m^2, times in seconds.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class Recorder(Protocol):
    def set_time(self, step: int, sim_time_s: float) -> None:
        """Set the timeline for what follows: loop step and backend clock."""

    def scene(self, scene, backend) -> None:
        """Once, at the start: the scene and the backend."""

    def image(self, image) -> None:
        """Once: the electric image the filter uses."""

    def truth(self, truth_xy_m) -> None:
        """Once, when known: (2,) the true target (or map origin) position."""

    def carriage(self, xy_m, backend) -> None:
        """After each move: (2,) where the carriage reached."""

    def reading(self, measurement) -> None:
        """After each measurement: the backend's Measurement."""

    def belief(self, particles_xy_m, estimate_xy_m, cov_m2, spread_m: float) -> None:
        """After each update: (M, 2) particles, (2,) estimate, (2, 2) covariance, sqrt(trace)."""

    def options(self, options_xy_m, choice_index: int, votes_or_none) -> None:
        """After each decision: (K, 2) options, the chosen index, (K,) votes or None."""

    def path(self, path_xy_m) -> None:
        """After each move: (n, 2) the path so far."""

    # Optional (the loop calls it only if present): ``event(text)`` after each move, one call per
    # line of what the backend said happened (a rig's operator holding the gantry, and its end).


class NullRecorder:
    """Records nothing."""

    def set_time(self, step, sim_time_s):
        pass

    def scene(self, scene, backend):
        pass

    def image(self, image):
        pass

    def truth(self, truth_xy_m):
        pass

    def carriage(self, xy_m, backend):
        pass

    def reading(self, measurement):
        pass

    def belief(self, particles_xy_m, estimate_xy_m, cov_m2, spread_m):
        pass

    def options(self, options_xy_m, choice_index, votes_or_none):
        pass

    def path(self, path_xy_m):
        pass

    def event(self, text):
        pass


class HistoryRecorder(NullRecorder):
    """Keeps the beliefs and decisions in memory (for Fig. 6 and for tests)."""

    def __init__(self):
        self.beliefs: list[dict] = []
        self.decisions: list[dict] = []
        self.carriages: list = []
        self.events: list = []             # (step, text)
        self._step = 0

    def set_time(self, step, sim_time_s):
        self._step = step

    def carriage(self, xy_m, backend):
        self.carriages.append((self._step, xy_m.copy()))

    def belief(self, particles_xy_m, estimate_xy_m, cov_m2, spread_m):
        self.beliefs.append(dict(step=self._step, particles=particles_xy_m.copy(),
                                 estimate=estimate_xy_m.copy(), cov=cov_m2.copy(), spread=spread_m,
                                 carriage=self.carriages[-1][1] if self.carriages else None))

    def event(self, text):
        self.events.append((self._step, str(text)))

    def options(self, options_xy_m, choice_index, votes_or_none):
        self.decisions.append(dict(step=self._step, options=options_xy_m.copy(), choice=choice_index,
                                   votes=None if votes_or_none is None else votes_or_none.copy()))


class TeeRecorder:
    """Passes every call on to several recorders (e.g. a PNG history and a rerun recording)."""

    _METHODS = ("set_time", "scene", "image", "truth", "carriage", "reading", "belief", "options", "path", "event",
                "identity")

    def __init__(self, *recorders):
        self.recorders = tuple(r for r in recorders if r is not None)
        for name in self._METHODS:
            calls = [getattr(r, name) for r in self.recorders if hasattr(r, name)]

            def fan(*args, _calls=calls, **kw):
                for c in _calls:
                    c(*args, **kw)
            setattr(self, name, fan)

    def close(self) -> None:
        for r in self.recorders:
            close = getattr(r, "close", None)
            if close is not None:
                close()
