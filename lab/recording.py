"""Recording a localisation to rerun: an ``.rrd`` file, a spawned viewer, or a running one.

:class:`RerunRecorder` implements the estimator's ``Recorder`` protocol
(``electrolocation.estimator.recorder``) on an ``rr.RecordingStream`` it is given; nothing here
logs to rerun's global stream. The entity paths and timelines are listed in
``docs/rerun.md`` and named in :mod:`electrolocation.lab.rerun_scene`.

The commands build their recorder with :func:`recorder_from_args` (``--rrd``,
``--spawn``, ``--connect``); with none of them they get a recorder that does
nothing and costs nothing. ``table1 --rrd-dir DIR`` uses :func:`recorder_for_trial`.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import math
import os
import sys
import threading
import time
import uuid
import weakref
from pathlib import Path

import numpy as np
import rerun as rr
from rerun.chunk import Chunk

from electrolocation.lab import rerun_scene as rs
from electrolocation.estimator.recorder import NullRecorder

APP_ID = "electrolocation"
VIEWER_PORT = 9876
# Half-axes of the 95 % ellipse of a 2-D Gaussian: sqrt(chi2_2(0.95)) = sqrt(-2 ln 0.05) sigmas.
ELLIPSE_SIGMAS = math.sqrt(-2.0 * math.log(0.05))
_ELLIPSE_POINTS = 64
_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, _ELLIPSE_POINTS + 1)),
                    np.sin(np.linspace(0, 2 * np.pi, _ELLIPSE_POINTS + 1))], axis=1)

PARTICLE_RGBA = (40, 90, 220, 150)
ESTIMATE_RGBA = (255, 140, 0, 255)
PATH_RGBA = (60, 60, 60, 255)
OPTION_RGBA = (150, 150, 150, 255)
CHOICE_RGBA = (20, 170, 80, 255)
TRUTH_RGBA = (220, 30, 30, 255)


class RecordingError(ValueError):
    """A recording could not be opened (bad URL, unwritable file). The message says which."""


class NoRecording(NullRecorder):
    """Records nothing (an ``electrolocation.estimator.recorder.NullRecorder``); has ``close()`` and works
    as a context manager, like RerunRecorder."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def covariance_ellipse(centre_m, cov_m2, *, sigmas: float = ELLIPSE_SIGMAS) -> np.ndarray | None:
    """(65, 2) closed outline of the ``sigmas`` ellipse of ``cov_m2`` around ``centre_m``,
    or None if the covariance is not finite.

    The 2x2 eigen-decomposition in closed form (it runs every step; ``eigh`` costs more
    than the rest of it): eigenvalues (a+c)/2 +/- sqrt(((a-c)/2)^2 + b^2), major axis at
    half of atan2(2b, a-c).
    """
    (a, b), (b2, c) = np.asarray(cov_m2, float).reshape(2, 2).tolist()
    x0, y0 = (float(v) for v in np.asarray(centre_m, float).reshape(2))
    if not all(math.isfinite(v) for v in (a, b, b2, c, x0, y0)):
        return None
    b = 0.5 * (b + b2)
    mid, half = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
    r1, r2 = sigmas * math.sqrt(max(mid + half, 0.0)), sigmas * math.sqrt(max(mid - half, 0.0))
    th = 0.5 * math.atan2(2.0 * b, a - c)
    ct, st = math.cos(th), math.sin(th)
    axes = np.array([[r1 * ct, -r2 * st], [r1 * st, r2 * ct]])     # columns: scaled principal axes
    return np.array([x0, y0]) + _CIRCLE @ axes.T


@functools.cache
def _style_chunks() -> tuple:
    """The static styles every recording starts with, as chunks (electrolocation.lab.rerun_scene.static_chunks)."""
    return rs.static_chunks((
        (rs.VOLTS, rr.SeriesLines(names="mean reading [V]")),
        (rs.SATURATED, rr.SeriesPoints(names="saturated (1 = at the rail)", markers="cross")),
        (rs.SPREAD, rr.SeriesLines(names="sqrt(trace P) [mm]")),
        (rs.PARTICLES, rr.Points2D.from_fields(colors=[PARTICLE_RGBA], radii=[-1.5])),
        (rs.ESTIMATE, rr.Points2D.from_fields(colors=[ESTIMATE_RGBA], radii=[-5.0], labels=["estimate"])),
        (rs.COVARIANCE, rr.LineStrips2D.from_fields(colors=[ESTIMATE_RGBA], radii=[-1.0], labels=["95 %"])),
        (rs.OPTIONS, rr.Points2D.from_fields(colors=[OPTION_RGBA], radii=[-3.0], show_labels=True)),
        (rs.CHOICE, rr.Points2D.from_fields(colors=[CHOICE_RGBA], radii=[-5.0])),
        (rs.PATH, rr.LineStrips2D.from_fields(colors=[PATH_RGBA], radii=[-1.0])),
        (rs.ELECTRODES, rr.Points3D.from_fields(colors=list(rs.ELECTRODE_RGBA), radii=[0.002],
                                                labels=list(rs.ELECTRODE_ORDER))),
    ))


_IMAGE_CACHE = rs.BoundedCache(8)


def _image_chunks(image) -> tuple:
    """The two static tensor chunks of an ElectricImage, converted once per image object
    (a table run hands every trial of a condition the same image)."""
    hit = _IMAGE_CACHE.of(image)
    if hit is not None:
        return hit
    ave = np.asarray(image.ave_v, np.float32)
    var = np.asarray(image.var_v, np.float32)
    a = float(np.nanmax(np.abs(ave))) if np.any(np.isfinite(ave)) else 0.0
    v = float(np.nanmax(var)) if np.any(np.isfinite(var)) else 0.0
    a, v = a or 1.0, v or 1.0
    names = ["x_s", "y_s"]
    logs = rs.static_chunks(((rs.IMAGE_AVE, rr.Tensor(ave, dim_names=names, value_range=(-a, a))),
                             (rs.IMAGE_VAR, rr.Tensor(var, dim_names=names, value_range=(0.0, v)))))
    return _IMAGE_CACHE.put_for(image, logs)


@functools.lru_cache(maxsize=16)
def _truth_chunks(x_m: float, y_m: float) -> tuple:
    return rs.static_chunks(((rs.TRUTH, rr.Points2D([[x_m, y_m]], colors=[TRUTH_RGBA], radii=[-6.0],
                                                    labels=["truth"])),))


_COMPONENT_TYPES: dict = {}


def _described(archetype, name: str, data) -> rr.DescribedComponentBatch:
    """Field ``name`` of ``archetype`` holding ``data``, as the component batch that
    ``archetype.from_fields(**{name: data})`` would carry, without building the whole
    archetype each time: the descriptor of (archetype, field) and its batch type
    (``rr.components.<Component>Batch``) are looked up once. ``.partition()`` makes a column."""
    hit = _COMPONENT_TYPES.get((archetype, name))
    if hit is None:
        (batch,) = archetype.from_fields(**{name: data}).as_component_batches()
        descriptor = batch.component_descriptor()
        batch_type = getattr(rr.components, f"{descriptor.component_type.rsplit('.', 1)[-1]}Batch", None)
        if batch_type is not None:
            _COMPONENT_TYPES[(archetype, name)] = (batch_type, descriptor)
        return batch                  # (a field whose batch type is not found is built in full each time)
    batch_type, descriptor = hit
    return rr.DescribedComponentBatch(batch_type(data), descriptor)


class _Emitter:
    """Keeps the rows logged and sends them as columns: one ``send_chunks`` call for all
    entities, each entity one chunk with its own ``step`` and ``sim_time`` per row.

    Batched (a file only): every ``flush_every`` steps and at ``flush()``.
    Live (a viewer watching): at most ``max_delay_s`` (0.2 s, the batching delay rerun
    itself applies by default) after a row was logged, by the next call after that or,
    while the run waits (a gantry move on the rig), by a background timer. Converting
    rows in bulk costs a fraction of logging them one by one (``rec.log``: about 60 us
    a row when warm, several times that between the loop's numerical work, 14 rows a
    step); on the twin, whose trials take a tenth of a second, a run goes out in one or
    two sends.
    """

    def __init__(self, rec: rr.RecordingStream, *, live: bool, flush_every: int = 64,
                 max_delay_s: float = 0.2):
        self.rec, self.live, self.flush_every = rec, live, int(flush_every)
        self.max_delay_s = float(max_delay_s)
        self.step, self.t_s = 0, 0.0
        self._rows: dict = {}
        self._steps_kept: set[int] = set()
        self._first_row_at: float | None = None     # monotonic time of the oldest unsent row
        self._lock = threading.RLock()              # the timer thread flushes too
        self._wake = threading.Condition(self._lock)
        self._stopped = False
        self._timer: threading.Thread | None = None
        # Batched, the chunks sent are kept until the stream is finished: the last reference
        # to their Python-owned (pyarrow) buffers is then dropped by Python, not by rerun's
        # file writer, which would have to wait for the GIL to free them.
        self._sent: list = []

    def set_time(self, step: int, t_s: float) -> None:
        self.step, self.t_s = int(step), float(t_s)
        if not self.live and self.step not in self._steps_kept:
            if len(self._steps_kept) >= self.flush_every:
                self.flush()
            self._steps_kept.add(self.step)

    def __call__(self, entity: str, archetype, **fields) -> None:
        with self._lock:
            key = (entity, archetype)
            buf = self._rows.get(key)
            if buf is None:
                buf = self._rows[key] = ([], [], {name: [] for name in fields})
            if fields.keys() != buf[2].keys():
                raise ValueError(f"recorder: {entity} logged with fields {sorted(fields)}, "
                                 f"earlier with {sorted(buf[2])}")
            buf[0].append(self.step)
            buf[1].append(self.t_s)
            for name, batch in fields.items():
                buf[2][name].append(batch)
            if self._stopped:             # logged after close(): nothing will send it later
                self.flush()
            elif not self.live:
                return
            elif self._first_row_at is None:
                self._first_row_at = time.monotonic()
                if self._timer is None:
                    self._timer = threading.Thread(target=self._timed_flusher, name="rerun-recorder-flush",
                                                   daemon=True)
                    self._timer.start()
                else:
                    self._wake.notify()
            elif time.monotonic() - self._first_row_at >= self.max_delay_s:
                self.flush()

    _IDLE_EXIT_S = 1.0

    def _timed_flusher(self) -> None:
        """Sends rows when they have waited ``max_delay_s`` and no new row came to send them
        (the run is waiting, e.g. on a gantry move). Ends after a second with nothing to send,
        so that a recorder nobody closes is not kept alive by it; the next row starts it again."""
        with self._lock:
            idle_since = time.monotonic()
            while not self._stopped:
                now = time.monotonic()
                if self._first_row_at is None:
                    if now - idle_since >= self._IDLE_EXIT_S:
                        break
                    self._wake.wait(self._IDLE_EXIT_S - (now - idle_since))
                    continue
                due = self._first_row_at + self.max_delay_s
                if now >= due:
                    self.flush()
                    idle_since = time.monotonic()
                else:
                    self._wake.wait(due - now)
            self._timer = None

    def stop(self) -> None:
        """No more timed sends (``close()``; then ``flush()`` sends what is left, and rows
        logged later go out at once)."""
        with self._lock:
            self._stopped = True
            self._wake.notify_all()
            timer = self._timer
        if timer is not None and timer is not threading.current_thread():
            timer.join()

    def finish(self) -> None:
        """``stop()``, then send what is left."""
        self.stop()
        self.flush()

    def flush(self) -> None:
        with self._lock:
            chunks = []
            indexes: dict = {}       # entities logged together share their time columns
            for (entity, archetype), (steps, times, fields) in self._rows.items():
                key = (tuple(steps), tuple(times))
                if key not in indexes:
                    indexes[key] = [rr.TimeColumn(rs.STEP, sequence=np.array(steps, np.int64)),
                                    rr.TimeColumn(rs.SIM_TIME, duration=np.array(times, np.float64))]
                columns = []
                for name, batches in fields.items():
                    lengths = [len(b) for b in batches]
                    if all(isinstance(b, np.ndarray) for b in batches):
                        data = np.concatenate(batches)
                    else:
                        data = [item for b in batches for item in b]
                    columns.append(_described(archetype, name, data).partition(lengths))
                chunks.append(Chunk.from_columns(entity, indexes[key], columns))
            self._rows.clear()
            self._steps_kept.clear()
            self._first_row_at = None
            if chunks:
                self.rec.send_chunks(chunks)     # one call for every entity
                if not self.live:
                    self._sent.extend(chunks)

    def take_sent(self) -> list:
        """The chunks kept since the last call (batched mode), handed to whoever finishes the stream."""
        with self._lock:
            taken, self._sent = self._sent, []
            return taken


def _send_held_rows(emitter_ref) -> None:
    emitter = emitter_ref()
    if emitter is not None:
        emitter.finish()


class RerunRecorder:
    """Logs one localisation run to ``rec`` (see docs/rerun.md for what goes where).

    Args:
        rec: the stream to log to; its sinks (file, viewer) are the caller's choice.
        scene: the scene, if known before ``scene()`` is called (for electrode offsets).
        owns_stream: ``close()`` also disconnects the stream (set by :func:`open_recording` users).
        live: a viewer is watching: rows reach the stream at most 0.2 s after they are
            logged. With ``live=False`` rows are batched into columns and reach the
            stream every 64 steps and at ``close()``; use it when the stream goes only
            to a file.
        finish_in_background: ``close()`` (of an owned stream) hands rerun's part of the
            ending (writing the file and its index, delivering to a viewer, freeing the
            stream) to a background thread and returns; :func:`wait_for_recordings`
            waits for it, and so does the process before it exits.

    Rows carry their own ``step`` and ``sim_time``; the recorder does not set the
    stream's time (other logging to a caller's stream keeps its own timelines).
    """

    def __init__(self, rec: rr.RecordingStream, *, scene=None, owns_stream: bool = False, live: bool = True,
                 finish_in_background: bool = False):
        if not isinstance(rec, rr.RecordingStream):
            raise TypeError(f"RerunRecorder needs an rr.RecordingStream, got {type(rec).__name__}")
        self.rec = rec
        self._emit = _Emitter(rec, live=live)
        self._scene = scene
        self._geometry = None
        self._owns = owns_stream
        self._closed = False
        self.finish_in_background = bool(finish_in_background)
        self.geometry_paths: list[str] = []
        self._log_styles()
        if owns_stream:       # a caller that forgets close() still gets a complete file at exit
            self._close_at_exit = functools.partial(_close_reporting, self)
            atexit.register(self._close_at_exit)
        else:                 # and rows still held go to the caller's stream (held weakly)
            atexit.register(_send_held_rows, weakref.ref(self._emit))

    def _log_styles(self) -> None:
        """Colours, sizes and names, once and static: each step then logs only what changed
        (a component logged static holds at every time; rerun merges it with the timed ones)."""
        self.rec.send_chunks(_style_chunks())

    # --------------------------------------------------------------- Recorder protocol
    def set_time(self, step: int, sim_time_s: float) -> None:
        self._emit.set_time(step, sim_time_s)

    def scene(self, scene, backend) -> None:
        self._scene = scene
        self._geometry, self.geometry_paths = rs.log_scene(self.rec, scene, backend)

    def image(self, image) -> None:
        self.rec.send_chunks(_image_chunks(image))

    def truth(self, truth_xy_m) -> None:
        x, y = (float(v) for v in np.asarray(truth_xy_m, float).reshape(2))
        self.rec.send_chunks(_truth_chunks(x, y))

    def carriage(self, xy_m, backend) -> None:
        rs.log_carriage(self._emit, np.asarray(xy_m, float), backend, self._scene, self._geometry)

    def reading(self, measurement) -> None:
        self._emit(rs.VOLTS, rr.Scalars, scalars=np.array([float(measurement.mean_v)]))
        self._emit(rs.SATURATED, rr.Scalars, scalars=np.array([1.0 if measurement.saturated else 0.0]))

    def belief(self, particles_xy_m, estimate_xy_m, cov_m2, spread_m: float) -> None:
        emit = self._emit
        emit(rs.PARTICLES, rr.Points2D, positions=np.array(particles_xy_m, np.float32))
        est = np.asarray(estimate_xy_m, float).reshape(1, 2)
        emit(rs.ESTIMATE, rr.Points2D, positions=est)
        outline = covariance_ellipse(est[0], cov_m2)
        emit(rs.COVARIANCE, rr.LineStrips2D, strips=[] if outline is None else [outline])
        emit(rs.SPREAD, rr.Scalars, scalars=np.array([float(spread_m) * 1e3]))

    def options(self, options_xy_m, choice_index: int, votes_or_none) -> None:
        opts = np.array(options_xy_m, float)
        labels = [] if votes_or_none is None else [f"{n:.0f}" for n in np.asarray(votes_or_none, float)]
        self._emit(rs.OPTIONS, rr.Points2D, positions=opts, labels=labels)
        self._emit(rs.CHOICE, rr.Points2D, positions=opts[int(choice_index)].reshape(1, 2))

    def path(self, path_xy_m) -> None:
        self._emit(rs.PATH, rr.LineStrips2D, strips=[np.array(path_xy_m, float)])

    # --------------------------------------------------------------- lifetime
    def close(self, *, wait: bool | None = None, timeout_s: float = 10.0) -> None:
        """Flush everything logged; disconnect the stream if this recorder owns it.

        ``wait`` (default: not ``finish_in_background``): return only once an owned
        stream's file is complete and its viewer served; else this is done in the
        background (:func:`wait_for_recordings`). Rows are always converted and handed
        to the stream here. A viewer that cannot be reached, or a file that cannot be
        finished: in the background, one line on stderr, not a traceback, and among what
        :func:`wait_for_recordings` returns next (so the command exits non-zero); with
        ``wait``, RecordingError (the stream is disconnected all the same).
        """
        if self._closed:
            return
        self._closed = True
        if self._owns:
            atexit.unregister(self._close_at_exit)
        unsent = None
        try:
            self._emit.finish()
        except Exception as exc:  # noqa: BLE001 - the stream is finished all the same, then this is said
            unsent = RecordingError(f"rows logged to the recording could not be sent: {exc}")
        if not self._owns:
            _deliver(self.rec, timeout_s)
        else:
            job = functools.partial(_finish_stream, self.rec, self._emit.live, timeout_s, self._emit.take_sent())
            if self.finish_in_background if wait is None else not wait:
                _RELEASER.submit(jobs=[job], sweep=True)
                if unsent is not None:
                    _RELEASER.report(str(unsent))
                return
            try:
                _RELEASER.finish_now(job)
            finally:
                release_closed_recordings()    # frees this and earlier closed recordings, in the background
        if unsent is not None:
            raise unsent

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:                    # the block's own error goes on; the recording's is reported
            _close_reporting(self, wait=None)


def _close_reporting(recorder: "RerunRecorder", *, wait: bool | None = True) -> None:
    """``recorder.close(wait=wait)``, a RecordingError said in one line on stderr and kept for
    :func:`wait_for_recordings` instead of raised (at exit, or while another error is on its
    way out)."""
    try:
        recorder.close(wait=wait)
    except RecordingError as exc:
        _RELEASER.report(str(exc))


# ------------------------------------------------------------------- opening streams

_NO_VIEWER_NOTED = False


def _can_show_viewer() -> bool:
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _spawn_viewer(port: int) -> str | None:
    """Start a viewer on ``port`` (or reuse one there); its URL, or None with a note on stderr."""
    global _NO_VIEWER_NOTED
    reason = None
    if not _can_show_viewer():
        reason = "no display here (DISPLAY and WAYLAND_DISPLAY are unset)"
    else:
        try:
            rr.spawn(port=port, connect=False)
        except Exception as exc:  # noqa: BLE001 - any failure to start a viewer is reported, not raised
            reason = f"the rerun viewer would not start ({exc})"
    if reason is None:
        return f"rerun+http://127.0.0.1:{port}/proxy"
    if not _NO_VIEWER_NOTED:
        print(f"electrolocate: --spawn: {reason}; continuing without a viewer "
              f"(write a file with --rrd FILE and open it with `rerun FILE`)", file=sys.stderr)
        _NO_VIEWER_NOTED = True
    return None


def _file_sink(rrd) -> "rr.FileSink":
    """A file sink for ``rrd``, its folder made. A path that cannot be written fails here,
    with a message naming it, before any stream exists (rerun itself creates the file
    only when the sink is attached)."""
    path = Path(rrd)

    def cannot(why) -> RecordingError:
        return RecordingError(f"--rrd {str(path)!r}: cannot write the recording: {why}")

    if path.is_dir():
        raise cannot("it is a folder")
    for parent in path.parents:           # the nearest existing ancestor must be a folder
        if parent.exists():
            if not parent.is_dir():
                raise cannot(f"{str(parent)!r} is a file, not a folder")
            break
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise cannot(exc) from None
    try:
        with open(path, "ab"):       # can it be written? (appending keeps what is there until rerun writes)
            pass
    except OSError as exc:
        raise cannot(exc.strerror or exc) from None
    return rr.FileSink(str(path))


def _set_sinks(rec: rr.RecordingStream, sinks: list, blueprint) -> None:
    """``rec.set_sinks(*sinks)`` with ``blueprint`` as the default (converted once, see
    electrolocation.lab.rerun_scene.PreparedBlueprint); the blueprint streams it made go to the releaser."""
    prepared = rs.prepared_blueprint(blueprint)
    try:
        rec.set_sinks(*sinks, default_blueprint=prepared)
    finally:
        if isinstance(prepared, rs.PreparedBlueprint):
            _RELEASER.submit(prepared.take_streams())


def _deliver(rec: rr.RecordingStream, timeout_s: float) -> None:
    try:
        rec.flush(timeout_sec=timeout_s)
    except RuntimeError as exc:
        print(f"electrolocate: recording not fully delivered: {exc}", file=sys.stderr)


def _finish_stream(rec: rr.RecordingStream, live: bool, timeout_s: float, keep=()) -> None:
    """The end of an owned stream: deliver to a viewer, then disconnect (which completes a file).
    ``keep``: chunks to hold until then (see _Emitter); they go when the job does. Raises
    RecordingError, once the stream is disconnected, if a viewer did not get everything."""
    undelivered = None
    try:
        if live:
            try:
                rec.flush(timeout_sec=timeout_s)
            except RuntimeError as exc:
                undelivered = exc
        rec.disconnect()       # a file: flushes it, writes its index and closes it
    finally:
        _LIVE_STREAMS.discard(rec)
    if undelivered is not None:
        raise RecordingError(f"the viewer did not get the whole recording ({undelivered}); "
                             f"a file written beside it, if any, is complete")


def _failure_text(exc: Exception) -> str:
    """One line for a recording that went wrong at its end."""
    return str(exc) if isinstance(exc, RecordingError) else f"a recording could not be finished: {exc}"


class _Releaser:
    """Does what rerun needs after a recording ends, on a background thread.

    * **Finishing** recorders closed with ``finish_in_background``: deliver to a viewer,
      then disconnect (rerun then writes the file's index and closes it). This is rerun's
      own work (2-5 ms a recording) and releases the GIL, so it runs beside whatever the
      process does next (the next trial of a table, a command's figures), one recording
      after another. :func:`wait_for_recordings` waits for it, and so does the process at
      exit. A recording that fails to finish is reported on stderr and by
      :func:`wait_for_recordings`.
    * **Freeing threads.** rerun-sdk 0.41 keeps a dropped stream's batcher and stream
      threads (two a stream) until an orphan sweep, which only ``rr.init()`` runs, and
      keeps a blueprint stream alive after its data went to a recording until the
      blueprint stream is disconnected. A process opening one recording per trial
      (``table1 --rrd-dir``, a sweep worker, ``bench/bench_recorder.py``) would pile up
      thousands of idle threads, which slow the rest of the process down (measured: a
      twin trial 10-40 % slower after 60 recordings). So blueprint streams are handed
      over here once ``set_sinks`` has returned, and a closed recorder asks for a sweep,
      which frees the streams of the recorders closed before it (a table run keeps at
      most one closed stream's threads).

    rerun's sweep is process-wide: it flushes every recording, unsets the global one and
    drops every recording nothing else holds. So it runs only while it cannot touch
    anything but our own closed streams: no global or thread-local rerun recording is set
    (``rr.init()`` users keep theirs), and every stream made here has been closed by its
    recorder (a live stream to a slow or unreachable viewer would block the flush).
    Otherwise it waits for the next request. A stream the caller made and keeps open
    elsewhere in the process is flushed by it (up to about a second if its viewer is
    unreachable), never dropped. A failure of the housekeeping is reported once on
    stderr and the sweeps stop.
    """

    def __init__(self):
        self._lock = threading.Lock()        # guards the lists; never held across a rerun call
        self._work = threading.Lock()        # one thread at a time does the work, in order
        self._sweeping = threading.Lock()    # and one sweeps (after the work, outside _work)
        self._jobs: list = []
        self._streams: list = []
        self._sweep_asked = False
        self._due = threading.Event()
        self._thread: threading.Thread | None = None
        self._failed = False
        self._no_more_sweeps = False         # set at exit
        self.errors: list[str] = []          # recordings that failed to finish, until taken

    def submit(self, streams=(), *, jobs=(), sweep: bool = False) -> None:
        with self._lock:
            self._jobs.extend(jobs)
            self._streams.extend(streams)
            self._sweep_asked |= sweep
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._serve, name="rerun-releaser", daemon=True)
                self._thread.start()
        self._due.set()

    def _serve(self) -> None:
        while True:
            self._due.wait()
            self._due.clear()
            self.run()

    def run(self, *, sweep: bool | None = None) -> None:
        """Finish the recordings handed over and disconnect the blueprint streams, now, on
        this thread, until nothing is left; then sweep the orphans if safe and ``sweep`` is
        True, or None and a closed recorder asked for it. With ``sweep=False`` a sweep asked
        for is left to the background thread (the files are complete without it)."""
        with self._work:
            while True:
                with self._lock:
                    jobs, self._jobs = self._jobs, []
                    streams, self._streams = self._streams, []
                    if not (jobs or streams):
                        asked = self._sweep_asked
                        if sweep is not False:
                            sweep, self._sweep_asked = bool(sweep) or asked, False
                        elif asked:
                            self._due.set()          # the background thread sweeps
                        break
                try:
                    while jobs:
                        self._finish(jobs[0])
                        jobs.pop(0)
                    self._disconnect(streams)
                    streams = []
                finally:                     # interrupted (Ctrl-C): what is left is done next time
                    if jobs or streams:
                        with self._lock:
                            self._jobs[:0], self._streams[:0] = jobs, streams
        if sweep:
            self._sweep()

    @staticmethod
    def finish_now(job) -> None:
        """Run one finishing job on this thread; its failure is raised as RecordingError."""
        try:
            with _RERUN_LOCK:
                job()
        except RecordingError:
            raise
        except Exception as exc:  # noqa: BLE001 - said as a recording error, for the caller to report
            raise RecordingError(_failure_text(exc)) from exc

    def _finish(self, job) -> None:
        try:
            self.finish_now(job)
        except RecordingError as exc:       # one recording's failure must not stop the rest
            self.report(str(exc))

    def report(self, error: str) -> None:
        """One recording's failure: a line on stderr, and kept for :func:`wait_for_recordings`."""
        with contextlib.suppress(ValueError, OSError):   # stderr may be closed at exit
            print(f"electrolocate: {error}", file=sys.stderr)
        with self._lock:
            self.errors.append(error)

    def _disconnect(self, streams) -> None:
        try:
            with _RERUN_LOCK:
                for stream in streams:
                    stream.disconnect()
        except Exception as exc:  # noqa: BLE001 - housekeeping must never take a run down
            self._report(exc)

    def _sweep(self) -> None:
        try:
            with self._sweeping, _RERUN_LOCK:    # no stream half made meanwhile: the check holds
                if self._failed or self._no_more_sweeps or not self._sweep_is_safe():
                    return
                from rerun import bindings

                sweep_orphans = getattr(bindings, "flush_and_cleanup_orphaned_recordings", None)
                if sweep_orphans is not None:
                    sweep_orphans()
        except Exception as exc:  # noqa: BLE001 - housekeeping must never take a run down
            self._report(exc)

    def stop_sweeping(self) -> None:
        """No sweep from now on; returns once a sweep under way has ended (at exit, before
        rerun's own shutdown, which frees what is left)."""
        with self._sweeping:
            self._no_more_sweeps = True

    def take_errors(self) -> list[str]:
        with self._lock:
            errors, self.errors = self.errors, []
        return errors

    def _report(self, exc) -> None:
        if not self._failed:
            print(f"electrolocate: could not free closed rerun recordings ({exc}); "
                  f"their threads stay until the process exits", file=sys.stderr)
        self._failed = True

    @staticmethod
    def _sweep_is_safe() -> bool:
        if rr.get_global_data_recording() is not None or rr.get_thread_local_data_recording() is not None:
            return False
        return not list(_LIVE_STREAMS)

    def reset_after_fork(self) -> None:
        global _RERUN_LOCK
        _RERUN_LOCK = threading.Lock()
        self._lock, self._work, self._sweeping = threading.Lock(), threading.Lock(), threading.Lock()
        self._jobs, self._streams, self._thread = [], [], None
        self._due = threading.Event()


# rerun-sdk 0.41 deadlocks if one thread holds the GIL while it waits on rerun's registry of
# recordings (creating a stream does) while another holds that registry while it waits on a file
# sink (the orphan sweep does), whose writer thread waits on the GIL to free Python-owned (pyarrow)
# buffers. So creating a stream, tearing one down and sweeping take this lock, which a thread
# waits on with the GIL released. Found by a review: back-to-back recordings finished in the
# background hung after 1-37 of them.
_RERUN_LOCK = threading.Lock()
_RELEASER = _Releaser()
_LIVE_STREAMS: "weakref.WeakSet[rr.RecordingStream]" = weakref.WeakSet()   # made here, not yet closed
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_RELEASER.reset_after_fork)


def release_closed_recordings(*, wait: bool = False) -> None:
    """Free the threads of recordings nothing holds any more (see :class:`_Releaser`):
    in the background, or before returning with ``wait=True`` (which also finishes every
    recording closed in the background)."""
    if wait:
        _RELEASER.run(sweep=True)
    else:
        _RELEASER.submit(sweep=True)


def return_errors(errors) -> None:
    """Put back failures taken with :func:`wait_for_recordings` on someone else's behalf, for
    that caller's next call to return (``run_table`` takes those of earlier recordings)."""
    with _RELEASER._lock:
        _RELEASER.errors[:0] = list(errors)


def wait_for_recordings() -> list[str]:
    """Wait until every recording closed with ``finish_in_background`` is complete (its
    file written and closed, its viewer served). Returns what went wrong since the last
    call, one message per recording that failed to finish (also printed on stderr when it
    happened); an empty list when all went well. Freeing the closed streams' threads is
    left to the background thread (:func:`release_closed_recordings` with ``wait=True``
    waits for that too)."""
    _RELEASER.run(sweep=False)
    return _RELEASER.take_errors()


def _wait_at_exit() -> None:
    # registered after rerun's own exit handler (rerun is imported first), so it runs before it:
    # every file complete; no more sweeps (the threads go with the process; rerun's shutdown
    # frees what it holds), and none running when rerun's shutdown starts
    try:
        _RELEASER.stop_sweeping()
        _RELEASER.run(sweep=False)
    except Exception:  # noqa: BLE001 - nothing may be raised at exit
        pass


atexit.register(_wait_at_exit)


def open_recording(app_id: str = APP_ID, *, rrd=None, spawn: bool = False, connect: str | None = None,
                   name: str | None = None, blueprint=None,
                   port: int = VIEWER_PORT) -> rr.RecordingStream | None:
    """A new recording stream (fresh recording id) to a file, a spawned viewer and/or a viewer URL.

    Returns None when nothing could be opened: no sink asked for, or only ``spawn``
    where no viewer can run (a one-line note goes to stderr). Raises RecordingError
    for a malformed ``connect`` URL or an unwritable ``rrd`` path.
    """
    sinks = []
    if rrd:
        sinks.append(_file_sink(rrd))
    urls = []
    if spawn:
        url = _spawn_viewer(port)
        if url:
            urls.append(url)
    if connect and connect not in urls:
        urls.append(connect)
    for url in urls:
        try:
            sinks.append(rr.GrpcSink(url))
        except RuntimeError as exc:
            raise RecordingError(f"--connect {url!r}: not a viewer URL ({exc}); "
                                 f"expected e.g. rerun+http://127.0.0.1:{port}/proxy") from None
    if not sinks:
        return None
    with _RERUN_LOCK:        # never while the releaser tears a stream down or sweeps (see _RERUN_LOCK)
        rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
        try:
            _set_sinks(rec, sinks, blueprint)
        except (OSError, RuntimeError, ValueError) as exc:
            where = ", ".join([str(rrd)] * bool(rrd) + urls)
            raise RecordingError(f"cannot open the recording ({where}): {exc}") from None
        if name:
            rec.send_recording_name(name)
        _LIVE_STREAMS.add(rec)
    return rec


def _with_suffix(rrd, suffix: str | None):
    if not rrd or not suffix:
        return rrd
    p = Path(rrd)
    return p.with_name(f"{p.stem}-{_safe(suffix)}{p.suffix or '.rrd'}")


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text))


def recorder_from_args(args, scene=None, *, app_id: str = APP_ID, suffix: str | None = None):
    """The recorder a command asked for with ``--rrd`` / ``--spawn`` / ``--connect``.

    Call as ``recorder_from_args(args, scene)`` or ``recorder_from_args(args, app_id=..., scene=...)``.

    Returns :class:`NoRecording` when none is set (or only ``--spawn`` where no viewer
    can run), else a :class:`RerunRecorder` that owns its stream. ``suffix`` (e.g. a
    condition name) goes into the file name, ``run.rrd`` -> ``run-<suffix>.rrd``, and
    into the recording's name, so that several runs of one command stay apart.
    Call ``close()`` on the result (or use it in a ``with``): it hands the stream's
    ending to a background thread (``finish_in_background``), so call
    :func:`wait_for_recordings` before reading the file (``electrolocate``'s ``main``
    does, before it returns). Bad arguments exit with a one-line message naming the option.
    """
    rrd, spawn, connect = getattr(args, "rrd", None), bool(getattr(args, "spawn", False)), \
        getattr(args, "connect", None)
    if not (rrd or spawn or connect):
        return NoRecording()
    name = " ".join(p for p in (getattr(args, "command", None) or app_id,
                                getattr(scene, "name", None), suffix) if p)
    blueprint = rs.default_blueprint(scene)
    try:
        rec = open_recording(app_id, rrd=_with_suffix(rrd, suffix), spawn=spawn, connect=connect, name=name,
                             blueprint=blueprint)
    except RecordingError as exc:
        raise SystemExit(f"electrolocate: {exc}") from None
    if rec is None:
        return NoRecording()
    # a viewer watches only if one was reached: --connect, or --spawn where a viewer runs
    live = bool(connect) or (spawn and _can_show_viewer())
    return RerunRecorder(rec, scene=scene, owns_stream=True, live=live, finish_in_background=True)


def trial_rrd_path(rrd_dir, condition: str, controller: str, index: int) -> Path:
    """``DIR/<condition>-<controller>-<index:03d>.rrd``."""
    return Path(rrd_dir) / f"{_safe(condition)}-{_safe(controller)}-{int(index):03d}.rrd"


def recorder_for_trial(rrd_dir, condition: str, controller: str, index: int, *, scene=None,
                       app_id: str = APP_ID, finish_in_background: bool = False) -> "RerunRecorder":
    """A recorder writing one trial to :func:`trial_rrd_path` (for ``table1 --rrd-dir DIR``).

    Takes only plain values, so a worker process can build its own. A worker process
    should keep ``finish_in_background`` off: its pool may stop it without running the
    exit handlers that complete background work.
    """
    path = trial_rrd_path(rrd_dir, condition, controller, index)
    rec = open_recording(app_id, rrd=path, name=f"{condition} {controller} #{int(index)}",
                         blueprint=rs.default_blueprint(scene))
    return RerunRecorder(rec, scene=scene, owns_stream=True, live=False, finish_in_background=finish_in_background)
