"""Recording a localisation to rerun: an ``.rrd`` file, a spawned viewer, or a running one.

:class:`RerunRecorder` implements the estimator's ``Recorder`` protocol
(``electrolocation.estimator.recorder``) on an ``rr.RecordingStream`` it is given; nothing
here logs to rerun's global stream. The entity paths and timelines are listed in
``docs/rerun.md`` and named in :mod:`electrolocation.lab.rerun_scene`.

The commands build their recorder with :func:`recorder_from_args` (``--rrd``, ``--spawn``,
``--connect``, ``--serve-web``); with none of them they get a recorder that does nothing and costs
nothing. ``--serve-web`` (:mod:`electrolocation.lab.web`) is one more viewer URL: the process's own
gRPC proxy, which a browser reads.
``table1 --rrd-dir DIR`` uses :func:`recorder_for_trial`.

Everything goes through rerun's public API: static data with ``rec.log(..., static=True)``,
per-step rows kept as columns and sent with ``rec.send_columns`` (each row carries its own
``step`` and ``sim_time``; the stream's own time is left alone). With a viewer watching
(``live``) every row is sent as it is logged; to a file only, the rows of a run go out in one
call per entity when it closes. ``close()`` returns once the file is complete.
"""

# Over 500 lines: the recorder and the ways its stream is opened (file, spawned or running viewer,
# memory) share the stream's finishing and the at-exit close, which must see every stream opened here.

from __future__ import annotations

import atexit
import functools
import math
import os
import sys
import uuid
import weakref
from pathlib import Path

import numpy as np
import rerun as rr

from electrolocation.estimator.backend import UsageError
from electrolocation.estimator.recorder import NullRecorder
from electrolocation.lab import rerun_scene as rs
from electrolocation.lab.outputs import check_output_file

APP_ID = "electrolocation"
VIEWER_PORT = 9876
# Half-axes of the 95 % ellipse of a 2-D Gaussian: sqrt(chi2_2(0.95)) = sqrt(-2 ln 0.05) sigmas.
ELLIPSE_SIGMAS = math.sqrt(-2.0 * math.log(0.05))
_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 65)), np.sin(np.linspace(0, 2 * np.pi, 65))], axis=1)

PARTICLE_RGBA = (40, 90, 220, 150)
ESTIMATE_RGBA = (255, 140, 0, 255)
PATH_RGBA = (60, 60, 60, 255)
OPTION_RGBA = (150, 150, 150, 255)
CHOICE_RGBA = (20, 170, 80, 255)
TRUTH_RGBA = (220, 30, 30, 255)


class RecordingError(RuntimeError):
    """A recording could not be opened or finished (bad URL, unwritable file, unreachable
    viewer). The message says which."""


class NoRecording(NullRecorder):
    """Records nothing; has ``close()`` and works as a context manager, like RerunRecorder."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def covariance_ellipse(centre_m, cov_m2, *, sigmas: float = ELLIPSE_SIGMAS) -> np.ndarray | None:
    """(65, 2) closed outline of the ``sigmas`` ellipse of ``cov_m2`` around ``centre_m``,
    or None if the covariance is not finite."""
    cov = np.asarray(cov_m2, float).reshape(2, 2)
    centre = np.asarray(centre_m, float).reshape(2)
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(centre))):
        return None
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    axes = vecs * (sigmas * np.sqrt(np.maximum(vals, 0.0)))     # columns: scaled principal axes
    return centre + _CIRCLE @ axes.T


class _Rows:
    """Rows logged at the current (step, sim_time), kept per entity as columns until sent."""

    def __init__(self):
        self.step, self.t_s = 0, 0.0
        self._rows: dict = {}

    def add(self, entity: str, archetype, **fields) -> None:
        """One row of ``fields`` (each a batch: an array or a list) of ``archetype`` at ``entity``;
        rows of the same fields go into the same columns."""
        steps, times, columns = self._rows.setdefault((entity, archetype, tuple(fields)),
                                                       ([], [], {n: [] for n in fields}))
        steps.append(self.step)
        times.append(self.t_s)
        for name, batch in fields.items():
            columns[name].append(batch)

    def send(self, rec: rr.RecordingStream) -> None:
        for (entity, archetype, _), (steps, times, columns) in self._rows.items():
            lengths = [len(b) for b in next(iter(columns.values()))]
            data = {n: np.concatenate(b) if all(isinstance(x, np.ndarray) for x in b) else [i for x in b for i in x]
                    for n, b in columns.items()}
            rec.send_columns(entity,
                             indexes=[rr.TimeColumn(rs.STEP, sequence=np.array(steps, np.int64)),
                                      rr.TimeColumn(rs.SIM_TIME, duration=np.array(times, np.float64))],
                             columns=archetype.columns(**data).partition(lengths))
        self._rows.clear()


class RerunRecorder:
    """Logs one localisation run to ``rec`` (see docs/rerun.md for what goes where).

    Args:
        rec: the stream to log to; its sinks (file, viewer) are the caller's choice.
        scene: the scene, if known before ``scene()`` is called (for electrode offsets).
        owns_stream: ``close()`` also disconnects the stream, which completes its file
            (set by :func:`open_recording` users).
        live: a viewer is watching: each row goes to the stream as it is logged. With
            ``live=False`` (a file only) the rows are sent every ``flush_every`` (64) steps
            and when the recorder closes.
    """

    flush_every = 64

    def __init__(self, rec: rr.RecordingStream, *, scene=None, owns_stream: bool = False, live: bool = True):
        if not isinstance(rec, rr.RecordingStream):
            raise TypeError(f"RerunRecorder needs an rr.RecordingStream, got {type(rec).__name__}")
        self.rec = rec
        self.live = bool(live)
        self._rows = _Rows()
        self._steps_held = 0
        self._scene = scene
        self._geometry = None
        self._owns = owns_stream
        self._closed = False
        self.geometry_paths: list[str] = []
        self._log_styles()
        # a recorder nobody closes still sends its rows and completes its file at exit (before
        # rerun's own exit handler, registered earlier, runs)
        self._at_exit = functools.partial(_close_at_exit, weakref.ref(self))
        atexit.register(self._at_exit)

    def _log_styles(self) -> None:
        """Colours, sizes and names, once and static: each step then logs only what changed."""
        log = self.rec.log
        log(rs.VOLTS, rr.SeriesLines(names="mean reading [V]"), static=True)
        log(rs.SATURATED, rr.SeriesPoints(names="saturated (1 = at the rail)", markers="cross"), static=True)
        log(rs.SPREAD, rr.SeriesLines(names="sqrt(trace P) [mm]"), static=True)
        log(rs.PARTICLES, rr.Points2D.from_fields(colors=[PARTICLE_RGBA], radii=[-1.5]), static=True)
        log(rs.ESTIMATE, rr.Points2D.from_fields(colors=[ESTIMATE_RGBA], radii=[-5.0], labels=["estimate"]),
            static=True)
        log(rs.COVARIANCE, rr.LineStrips2D.from_fields(colors=[ESTIMATE_RGBA], radii=[-1.0], labels=["95 %"]),
            static=True)
        log(rs.OPTIONS, rr.Points2D.from_fields(colors=[OPTION_RGBA], radii=[-3.0], show_labels=True), static=True)
        log(rs.CHOICE, rr.Points2D.from_fields(colors=[CHOICE_RGBA], radii=[-5.0]), static=True)
        log(rs.PATH, rr.LineStrips2D.from_fields(colors=[PATH_RGBA], radii=[-1.0]), static=True)
        log(rs.ELECTRODES, rr.Points3D.from_fields(colors=list(rs.ELECTRODE_RGBA), radii=[0.002],
                                                   labels=list(rs.ELECTRODE_ORDER)), static=True)

    def _emit(self, entity: str, archetype, **fields) -> None:
        self._rows.add(entity, archetype, **fields)
        if self.live or self._closed:
            self._rows.send(self.rec)

    # --------------------------------------------------------------- Recorder protocol
    def set_time(self, step: int, sim_time_s: float) -> None:
        if int(step) != self._rows.step:
            self._steps_held += 1
            if self._steps_held > self.flush_every:     # a long run is not held in memory to the end
                self._rows.send(self.rec)
                self._steps_held = 1
        self._rows.step, self._rows.t_s = int(step), float(sim_time_s)

    def scene(self, scene, backend) -> None:
        self._scene = scene
        self._geometry, self.geometry_paths = rs.log_scene(self.rec, scene, backend)

    def image(self, image) -> None:
        rs.log_image(self.rec, image)

    def truth(self, truth_xy_m) -> None:
        xy = np.asarray(truth_xy_m, float).reshape(1, 2)
        self.rec.log(rs.TRUTH, rr.Points2D(xy, colors=[TRUTH_RGBA], radii=[-6.0], labels=["truth"]), static=True)

    def carriage(self, xy_m, backend) -> None:
        rs.log_carriage(self._emit, np.asarray(xy_m, float), backend, self._scene, self._geometry)

    def reading(self, measurement) -> None:
        self._emit(rs.VOLTS, rr.Scalars, scalars=np.array([float(measurement.mean_v)]))
        self._emit(rs.SATURATED, rr.Scalars, scalars=np.array([1.0 if measurement.saturated else 0.0]))

    def belief(self, particles_xy_m, estimate_xy_m, cov_m2, spread_m: float) -> None:
        self._emit(rs.PARTICLES, rr.Points2D, positions=np.array(particles_xy_m, np.float32))
        est = np.asarray(estimate_xy_m, float).reshape(1, 2)
        self._emit(rs.ESTIMATE, rr.Points2D, positions=est)
        outline = covariance_ellipse(est[0], cov_m2)
        self._emit(rs.COVARIANCE, rr.LineStrips2D, strips=[] if outline is None else [outline])
        self._emit(rs.SPREAD, rr.Scalars, scalars=np.array([float(spread_m) * 1e3]))

    def identity(self, summary: dict, diameters_m, weights, estimate_xy_m) -> None:
        """The belief's identity at this step (a scene with ``[identify]``): each class's
        probability and the diameter's estimate and sd as scalars, the diameter's marginal as a bar
        chart (40 bins over the prior's range, mm), and the estimated object as a 3-D sphere at the
        estimate, coloured by its class."""
        for name, p in summary["p_classes"].items():
            self._emit(f"{rs.IDENTITY}/p_class/{name}", rr.Scalars, scalars=np.array([float(p)]))
        if "yaw_rad" in summary:           # an elongated target's yaw ([identify] yaw = true): diameters_m are the yaws
            self._yaw(summary, diameters_m, weights, estimate_xy_m)
            return
        self._emit(f"{rs.IDENTITY}/diameter_mm", rr.Scalars, scalars=np.array([summary["diameter_m"] * 1e3]))
        self._emit(f"{rs.IDENTITY}/diameter_sd_mm", rr.Scalars, scalars=np.array([summary["diameter_sd_m"] * 1e3]))
        ident = getattr(self._scene, "identify", None)
        d = np.asarray(diameters_m, float) * 1e3
        lo, hi = (np.array(ident.diameter_range_m) * 1e3) if ident is not None else (float(d.min()), float(d.max()) + 1e-9)
        hist, _ = np.histogram(d, bins=40, range=(lo, hi), weights=np.asarray(weights, float))
        self.rec.set_time(rs.STEP, sequence=self._rows.step)
        self.rec.set_time(rs.SIM_TIME, duration=self._rows.t_s)
        self.rec.log(f"{rs.IDENTITY}/diameter_marginal", rr.BarChart(hist.astype(np.float32)))
        r = summary["diameter_m"] / 2
        z = 0.0
        if self._scene is not None and self._scene.objects:
            t = self._scene.objects[0]
            z = t.position_m[2] + t.radius_m - r if (ident is None or ident.hold == "top") else t.position_m[2]
        est = np.asarray(estimate_xy_m, float).reshape(2)
        colour = rs.CLASS_RGBA.get(summary["class"], (220, 60, 60, 160))
        self.rec.log(rs.IDENTITY_OBJECT, rr.Ellipsoids3D(centers=[[est[0], est[1], z]], half_sizes=[[r, r, r]],
                                                         colors=[colour], labels=[f"{summary['class']} "
                                                                                  f"{2 * r * 1e3:.1f} mm"]))

    def _yaw(self, summary: dict, yaws_rad, weights, estimate_xy_m) -> None:
        """The yaw's estimate and sd [deg] as scalars, its marginal (36 bins over 0-180 degrees) as a
        bar chart, and the estimated object as a 3-D ellipsoid (its known size) turned to the estimate."""
        yaw, sd = summary["yaw_rad"], summary["yaw_sd_rad"]
        if np.isfinite(yaw):
            self._emit(f"{rs.IDENTITY}/yaw_deg", rr.Scalars, scalars=np.array([float(np.degrees(yaw))]))
        if np.isfinite(sd):
            self._emit(f"{rs.IDENTITY}/yaw_sd_deg", rr.Scalars, scalars=np.array([float(np.degrees(sd))]))
        hist, _ = np.histogram(np.degrees(np.mod(np.asarray(yaws_rad, float), np.pi)), bins=36, range=(0.0, 180.0),
                               weights=np.asarray(weights, float))
        self.rec.set_time(rs.STEP, sequence=self._rows.step)
        self.rec.set_time(rs.SIM_TIME, duration=self._rows.t_s)
        self.rec.log(f"{rs.IDENTITY}/yaw_marginal", rr.BarChart(hist.astype(np.float32)))
        if not np.isfinite(yaw):
            return
        r = summary["diameter_m"] / 2
        z = self._scene.objects[0].position_m[2] if self._scene is not None and self._scene.objects else 0.0
        est = np.asarray(estimate_xy_m, float).reshape(2)
        colour = rs.CLASS_RGBA.get(summary["class"], (220, 60, 60, 160))
        half = 0.5 * float(yaw)            # a turn about z by the yaw, as a quaternion (x, y, z, w)
        self.rec.log(rs.IDENTITY_OBJECT, rr.Ellipsoids3D(
            centers=[[est[0], est[1], z]], half_sizes=[[r * summary["aspect"], r, r]],
            quaternions=[[0.0, 0.0, float(np.sin(half)), float(np.cos(half))]], colors=[colour],
            labels=[f"{summary['class']} yaw {np.degrees(yaw):.1f} +/- {np.degrees(sd):.1f} deg"]))

    def options(self, options_xy_m, choice_index: int, votes_or_none) -> None:
        opts = np.array(options_xy_m, float)
        if votes_or_none is None:
            self._emit(rs.OPTIONS, rr.Points2D, positions=opts)
        else:
            self._emit(rs.OPTIONS, rr.Points2D, positions=opts,
                       labels=[f"{n:.0f}" for n in np.asarray(votes_or_none, float)])
        self._emit(rs.CHOICE, rr.Points2D, positions=opts[int(choice_index)].reshape(1, 2))

    def path(self, path_xy_m) -> None:
        self._emit(rs.PATH, rr.LineStrips2D, strips=[np.array(path_xy_m, float)])

    def event(self, text: str) -> None:
        self._emit(rs.EVENTS, rr.TextLog, text=[str(text)], level=["WARN"])

    # --------------------------------------------------------------- lifetime
    def close(self, *, timeout_s: float = 10.0) -> None:
        """Send the rows kept; if this recorder owns the stream, deliver it to its viewer and
        disconnect it (which writes the file's index and closes it). Raises RecordingError if a
        viewer did not get everything (the stream is disconnected all the same)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self._at_exit)
        try:
            self._rows.send(self.rec)
        finally:
            if self._owns:
                _finish_stream(self.rec, self.live, timeout_s)
            else:
                try:
                    self.rec.flush(timeout_sec=timeout_s)
                except RuntimeError as exc:
                    raise RecordingError(f"recording not fully delivered: {exc}") from None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        try:                     # the block's own error goes on; the recording's is said
            self.close()
        except RecordingError as err:
            print(f"electrolocate: {err}", file=sys.stderr)


def _close_at_exit(recorder_ref) -> None:
    recorder = recorder_ref()
    if recorder is not None:
        try:
            recorder.close()
        except Exception as exc:  # noqa: BLE001 - nothing may be raised at exit; say it instead
            print(f"electrolocate: a recording could not be finished at exit: {exc}", file=sys.stderr)


def _finish_stream(rec: rr.RecordingStream, live: bool, timeout_s: float) -> None:
    undelivered = None
    try:
        if live:
            try:
                rec.flush(timeout_sec=timeout_s)
            except RuntimeError as exc:
                undelivered = exc
        rec.disconnect()       # a file: flushes it, writes its index and closes it
    finally:
        _OPEN_STREAMS.discard(rec)
        _free_closed_streams()
    if undelivered is not None:
        raise RecordingError(f"the viewer did not get the whole recording ({undelivered}); "
                             f"a file written beside it, if any, is complete")


# rerun-sdk 0.41.0 keeps the two threads (batcher and sink) of a disconnected, dropped
# RecordingStream until an orphan sweep, which its public API runs only inside rr.init().
# Measured: 400 closed file recordings leave 800 idle threads that use about 6 % of a core
# between them, so a run that records every trial (table1 --rrd-dir) slows itself down. The
# sweep flushes every recording in the process and drops the unreferenced ones; it runs only
# when that cannot touch anything but streams closed here: no global or thread-local rerun
# recording is set (an rr.init() user keeps theirs) and every stream opened here is closed.
# Not worked around: the blueprint stream that set_sinks(default_blueprint=...) creates for
# each recording stays alive (two threads) even after a sweep; the public API gives no handle
# to close it.
_OPEN_STREAMS: "weakref.WeakSet[rr.RecordingStream]" = weakref.WeakSet()


def _free_closed_streams() -> None:
    if _OPEN_STREAMS or rr.get_global_data_recording() is not None \
            or rr.get_thread_local_data_recording() is not None:
        return
    from rerun import bindings
    sweep = getattr(bindings, "flush_and_cleanup_orphaned_recordings", None)
    if sweep is not None:
        sweep()


# ------------------------------------------------------------------- opening streams

_NO_VIEWER_NOTED = False


def can_show_viewer() -> bool:
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def spawn_viewer(port: int = VIEWER_PORT) -> str | None:
    """Start a viewer on ``port`` (or reuse one there); its URL, or None with a note on stderr."""
    global _NO_VIEWER_NOTED
    reason = None
    if not can_show_viewer():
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


def check_connect_url(url: str, *, port: int = VIEWER_PORT) -> None:
    """Raise UsageError if ``url`` is not a rerun viewer URL (nothing is connected)."""
    try:
        rr.GrpcSink(url)
    except RuntimeError as exc:
        raise UsageError(f"--connect {url!r}: not a viewer URL ({exc}); "
                             f"expected e.g. rerun+http://127.0.0.1:{port}/proxy") from None


def open_recording(app_id: str = APP_ID, *, rrd=None, spawn: bool = False, connect=None,
                   name: str | None = None, blueprint=None,
                   port: int = VIEWER_PORT) -> rr.RecordingStream | None:
    """A new recording stream (fresh recording id) to a file, a spawned viewer and/or viewer URLs
    (``connect``: one URL or several; each gets the whole stream).

    Returns None when nothing could be opened: no sink asked for, or only ``spawn`` where no
    viewer can run (a one-line note goes to stderr). Raises UsageError (an OutputError) for a
    malformed ``connect`` URL or an unwritable ``rrd`` path, before any stream exists.
    """
    sinks = []
    if rrd:
        check_output_file("--rrd", rrd)
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(rrd)))
    urls = []
    if spawn:
        url = spawn_viewer(port)
        if url:
            urls.append(url)
    for url in [connect] if isinstance(connect, str) else list(connect or ()):
        if url and url not in urls:
            urls.append(url)
    for url in urls:
        check_connect_url(url, port=port)
        sinks.append(rr.GrpcSink(url))
    if not sinks:
        return None
    rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
    try:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    except (OSError, RuntimeError, ValueError) as exc:
        where = ", ".join([str(rrd)] * bool(rrd) + urls)
        raise RecordingError(f"cannot open the recording ({where}): {exc}") from None
    if name:
        rec.send_recording_name(name)
    _OPEN_STREAMS.add(rec)
    return rec


def open_memory_recording(app_id: str = APP_ID, *, name: str | None = None, blueprint=None):
    """A new recording stream kept in memory: (stream, its rerun MemoryRecording). Finish it with
    :func:`finish_memory_recording`, which gives the ``.rrd`` bytes."""
    rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
    memory = rec.memory_recording()
    if blueprint is not None:
        rec.send_blueprint(blueprint)
    if name:
        rec.send_recording_name(name)
    _OPEN_STREAMS.add(rec)
    return rec, memory


def finish_memory_recording(rec: rr.RecordingStream, memory) -> bytes:
    """Everything logged to an :func:`open_memory_recording` stream, as ``.rrd`` bytes; the stream
    is closed. It is flushed and drained before it is disconnected: in rerun-sdk 0.41 a disconnect
    first leaves the memory recording empty (measured: 60 bytes, the header, for 50 rows)."""
    try:
        rec.flush()
        data = bytes(memory.drain_as_bytes())
        rec.disconnect()
    finally:
        _OPEN_STREAMS.discard(rec)
        _free_closed_streams()
    return data


def _with_suffix(rrd, suffix: str | None):
    if not rrd or not suffix:
        return rrd
    p = Path(rrd)
    return p.with_name(f"{p.stem}-{_safe(suffix)}{p.suffix or '.rrd'}")


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(text))


def viewer_urls(args, connect=None):
    """The viewer URLs a command streams to: ``connect`` (default ``--connect``; a URL, several,
    or None) and, with ``--serve-web``, this process's gRPC proxy, which is started here (and its
    page's URL printed) if it is not yet. A tuple, or None if there is none."""
    connect = getattr(args, "connect", None) if connect is None else connect
    urls = [connect] if isinstance(connect, str) else list(connect or ())
    addr = getattr(args, "serve_web", None)
    if addr is not None:
        from electrolocation.lab.web import serve
        urls.append(serve(addr).url)
    return tuple(u for u in urls if u) or None


def recorder_from_args(args, scene=None, *, app_id: str = APP_ID, suffix: str | None = None):
    """The recorder a command asked for with ``--rrd`` / ``--spawn`` / ``--connect`` /
    ``--serve-web`` (several together: one stream to each).

    Returns :class:`NoRecording` when none is set (or only ``--spawn`` where no viewer can
    run), else a :class:`RerunRecorder` that owns its stream; ``close()`` it (or use it in a
    ``with``) and its file is complete. ``suffix`` (e.g. a condition name) goes into the file
    name, ``run.rrd`` -> ``run-<suffix>.rrd``, and into the recording's name.
    """
    rrd, spawn = getattr(args, "rrd", None), bool(getattr(args, "spawn", False))
    if not (rrd or spawn or getattr(args, "connect", None) or getattr(args, "serve_web", None) is not None):
        return NoRecording()
    connect = viewer_urls(args)
    name = " ".join(p for p in (getattr(args, "command", None) or app_id, getattr(scene, "name", None), suffix) if p)
    rec = open_recording(app_id, rrd=_with_suffix(rrd, suffix), spawn=spawn, connect=connect, name=name,
                         blueprint=rs.default_blueprint(scene))
    if rec is None:
        return NoRecording()
    # a viewer watches only if one was reached: --connect or --serve-web, or --spawn where a viewer runs
    live = bool(connect) or (spawn and can_show_viewer())
    return RerunRecorder(rec, scene=scene, owns_stream=True, live=live)


def trial_rrd_path(rrd_dir, condition: str, controller: str, index: int) -> Path:
    """``DIR/<condition>-<controller>-<index:03d>.rrd``."""
    return Path(rrd_dir) / f"{_safe(condition)}-{_safe(controller)}-{int(index):03d}.rrd"


def recorder_for_trial(rrd_dir, condition: str, controller: str, index: int, *, scene=None,
                       app_id: str = APP_ID) -> RerunRecorder:
    """A recorder writing one trial to :func:`trial_rrd_path` (for ``table1 --rrd-dir DIR``)."""
    path = trial_rrd_path(rrd_dir, condition, controller, index)
    rec = open_recording(app_id, rrd=path, name=f"{condition} {controller} #{int(index)}",
                         blueprint=rs.default_blueprint(scene))
    return RerunRecorder(rec, scene=scene, owns_stream=True, live=False)
