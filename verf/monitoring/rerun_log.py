"""A Rerun recording (.rrd) of a monitored run or of one check, to open with ``rerun FILE.rrd``.

What it holds, with the timelines ``frame`` (the frame's index) and ``time`` (seconds since the run's first frame):

- ``camera/photo`` the sensor image, ``camera/render`` the map rendered at the estimate, each with its
  ``.../matches`` (Points2D): the forward-backward-consistent points the monitors decided on, on the render and
  where they went in the photo, and ``camera/photo/flow`` (LineStrips2D) from one to the other;
- ``confidence/METHOD`` (Scalars) each monitor's confidence; ``state/alert``, ``state/blind`` and ``state/decision``
  (1 accept, 0 reject, -1 cannot verify, absent when not checked), ``error/true_over_epsilon`` with ground truth,
  ``error/pnp_offset_over_epsilon`` VERF-PnP's estimated offset; ``verdict`` (TextLog) the decision and reason of
  each frame, ``events`` (TextLog) alerts and blind states raised and cleared;
- ``world/estimate``, ``world/corrected`` (VERF-PnP's ``corrected_world_from_cam``, cleared on frames without one)
  and ``world/truth`` (when known): Transform3D world_from_cam, each with a ``cam`` child holding the Pinhole
  (camera_xyz RDF: verf's OpenCV camera frame) that Rerun draws as a frustum; ``world/map`` (static Points3D)
  the map as a point cloud and ``world/path/*`` (static LineStrips3D) the whole trajectories.

rerun-sdk is imported only here, and only when a recording is asked for. Nothing is spawned or served. The
stream goes to a file, which works headless, and/or live to a Rerun viewer that is already listening (``rerun`` on
this machine listens on port 9876; ``rerun --serve-grpc`` on another, then ``rerun --connect`` to it): see
:func:`viewer_url`. The live stream is sent from a process of its own, so a viewer that goes away or stops
answering during a run loses the live view, not the run or its file.
"""

from __future__ import annotations

import socket
import sys
import uuid
import weakref
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence
from urllib.parse import urlsplit

import numpy as np

from verf.errors import BackendUnavailableError, InvalidInputError

MAX_MAP_POINTS = 200_000
"""Most points of the map's point cloud."""
CLOUD_VIEWS = 8
"""Views whose depth is back-projected for a map that renders depth (a mesh map)."""
CLOUD_STRIDE = 4
"""Pixel stride of that back-projection."""
JPEG_QUALITY = 90
"""The photos and renders are stored as JPEG of this quality (a tenth of the raw size); None: raw RGB."""
DECISION_VALUE = {"accept": 1.0, "reject": 0.0, "cannot-verify": -1.0}
VIEWER_SCHEMES = ("rerun", "rerun+http", "rerun+https")
"""The schemes of a Rerun viewer's gRPC address (as ``rerun --connect`` takes them)."""
VIEWER_PROBE_S = 3.0
"""Seconds to wait for a viewer's port to answer before the run starts."""
LIVE_QUEUE = 64
"""Frames that may wait for the live view's process; a frame beyond them is dropped whole, not waited for."""
LIVE_CLOSE_S = 5.0
"""Seconds the live view's process has, once the run ends, to send what it still holds."""
RELAY_START_S = 30.0
"""Seconds the live view's process may take to start (import rerun, open the stream) before it counts as failed."""
RELAY_POLL_S = 0.5
"""How often the live view's process, waiting for frames, checks that the run's process is still there."""


def require_rerun():
    """The ``rerun`` module (rerun-sdk); BackendUnavailableError, saying how to install it, when it is missing."""
    try:
        import rerun as rr
    except ImportError as e:
        raise BackendUnavailableError(
            f"--rerun needs rerun-sdk ({e}); install it with `pip install rerun-sdk`") from None
    return rr


def viewer_url(spec: str) -> str:
    """The gRPC address of a Rerun viewer from ``--rerun-connect``: a port (9876: ``rerun+http://127.0.0.1:9876/proxy``,
    the viewer ``rerun`` starts on this machine), ``HOST:PORT``, or a URL ``rerun+http://HOST:PORT/proxy``
    (``rerun://`` and ``rerun+https://`` too), as ``rerun --connect`` takes it. InvalidInputError otherwise."""
    text = str(spec).strip()
    if text.isdigit():
        text = f"127.0.0.1:{text}"
    if "://" not in text:
        text = f"rerun+http://{text}/proxy"
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as e:
        raise InvalidInputError(f"--rerun-connect {spec}: {e}") from None
    if parts.scheme not in VIEWER_SCHEMES or not parts.hostname or parts.path != "/proxy" or port is None \
            or not 0 < port < 65536:
        raise InvalidInputError(
            f"--rerun-connect {spec}: give a viewer's port (9876), HOST:PORT, or a URL "
            f"rerun+http://HOST:PORT/proxy (scheme {', '.join(s + '://' for s in VIEWER_SCHEMES)}, path /proxy)")
    return text


def check_viewer(url: str, timeout_s: float = VIEWER_PROBE_S) -> None:
    """Refuse, before a run starts, a viewer address where nothing listens (BackendUnavailableError): the SDK
    would otherwise retry in the background and give up only when the run ends."""
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname, parts.port), timeout=timeout_s):
            pass
    except OSError as e:
        raise BackendUnavailableError(
            f"--rerun-connect {url}: no Rerun viewer is listening there ({e.strerror or e}). Start one first: `rerun` "
            f"on this machine listens on port 9876; on another machine run `rerun --serve-grpc` and give its "
            f"HOST:PORT") from None


def live_viewer(spec: str) -> str:
    """``--rerun-connect``'s address, checked before any work is done: rerun-sdk installed, the address well formed
    (:func:`viewer_url`) and a viewer listening there (:func:`check_viewer`); -> the viewer's URL."""
    require_rerun()
    url = viewer_url(spec)
    check_viewer(url)
    return url


@dataclass
class FrameView:
    """What a recording shows of one checked frame beyond its FrameResult; made where the frame was checked."""

    photo: np.ndarray | None = None
    """uint8 RGB (H, W, 3): the sensor image."""
    render: np.ndarray | None = None
    """uint8 RGB (H, W, 3): the map rendered at the estimate; None when the sensor gate stopped before rendering."""
    points: np.ndarray | None = None
    """(N, 2) forward-backward-consistent points on the render (the points the monitors decided on)."""
    points_sensor: np.ndarray | None = None
    """(N, 2) where they are in the photo."""
    corrected_world_from_cam: np.ndarray | None = None
    """VERF-PnP's corrected pose (4, 4), when it gave one."""


def _u8(image) -> np.ndarray | None:
    if image is None:
        return None
    a = np.asarray(image)
    if a.size == 0 or a.ndim != 3:
        return None
    if a.dtype == np.uint8:
        return a
    return (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def view_of(image, observations: Mapping, raw_verdicts: Mapping) -> FrameView:
    """A FrameView from a frame's image, the observations ``check_frame`` made and the raw Verdicts."""
    obs = next(iter(observations.values()), None)
    corrected = None
    for v in raw_verdicts.values():
        c = getattr(v, "corrected_world_from_cam", None)
        if c is not None:
            corrected = np.asarray(c, float)
            break
    return FrameView(photo=_u8(image), render=None if obs is None else _u8(obs.render),
                     points=None if obs is None else np.asarray(obs.points, np.float32),
                     points_sensor=None if obs is None else np.asarray(obs.points_sensor, np.float32),
                     corrected_world_from_cam=corrected)


class _Tap:
    """A monitor as it is, that leaves its observation and verdict of each frame with a ViewCapture."""

    def __init__(self, monitor, name: str, capture: "ViewCapture"):
        self._monitor, self._name, self._capture = monitor, name, capture

    def __getattr__(self, attr):
        return getattr(self._monitor, attr)

    def observe(self, *args, **kwargs):
        obs = self._monitor.observe(*args, **kwargs)
        self._capture.observations[len(self._capture.observations)] = obs
        return obs

    def assess(self, observation, scene_map):
        verdict = self._monitor.assess(observation, scene_map)
        self._capture.verdicts[self._name] = verdict
        return verdict


class ViewCapture:
    """Taps a FrameChecker's monitors, so that ``check`` gives what ``FrameChecker.check`` gives (the checker runs
    unchanged) and the frame's view: the observation the monitors shared (render, consistent points) and VERF-PnP's
    corrected pose."""

    def __init__(self, checker):
        self.checker = checker
        self.observations: dict = {}
        self.verdicts: dict = {}
        checker.monitors = {n: _Tap(m, n, self) for n, m in checker.monitors.items()}

    def check(self, image: np.ndarray, world_from_est: np.ndarray) -> tuple[tuple, FrameView]:
        """-> (FrameChecker.check's result, the FrameView)."""
        self.observations, self.verdicts = {}, {}
        out = self.checker.check(image, world_from_est)
        return out, view_of(image, self.observations, self.verdicts)


# --------------------------------------------------------------------------------------------------
# The map as a point cloud
# --------------------------------------------------------------------------------------------------


def map_cloud(scene_map, intrinsics, poses: Sequence[np.ndarray], max_points: int = MAX_MAP_POINTS,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(points (N, 3) float32, colours (N, 3) uint8, how) of a map, N <= max_points; None when the map has neither
    Gaussians nor depth.

    A Gaussian map gives its splat means and base colours; a map with ``render_depth`` (a mesh map) gives its depth
    back-projected at up to CLOUD_VIEWS of ``poses``, every CLOUD_STRIDE-th pixel, coloured by its render.
    """
    rng = np.random.default_rng(seed)
    splats = getattr(scene_map, "splats", None)
    if splats is not None and hasattr(splats, "means"):
        pts = np.asarray(splats.means, np.float32)
        col = (np.asarray(splats.rgb_dc) * 255.0 + 0.5).astype(np.uint8)
        how = f"the {len(pts)} Gaussians' means"
    elif callable(getattr(scene_map, "render_depth", None)) and len(poses):
        picks = np.unique(np.linspace(0, len(poses) - 1, min(CLOUD_VIEWS, len(poses))).round().astype(int))
        v, u = np.mgrid[0:intrinsics.height:CLOUD_STRIDE, 0:intrinsics.width:CLOUD_STRIDE]
        u, v = u.ravel(), v.ravel()
        rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones(u.size)], 1)
        all_p, all_c = [], []
        for k in picks:
            T = np.asarray(poses[k], float)
            depth = np.asarray(scene_map.render_depth(intrinsics, T), float)[v, u]
            rgb = _u8(scene_map.render(intrinsics, T))[v, u]
            ok = np.isfinite(depth) & (depth > 0)
            p_cam = rays[ok] * depth[ok, None]  # z-depth
            all_p.append((p_cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
            all_c.append(rgb[ok])
        pts, col = np.concatenate(all_p), np.concatenate(all_c)
        how = f"the map's depth back-projected at {len(picks)} view{'s' if len(picks) > 1 else ''}, every {CLOUD_STRIDE}th pixel"
    else:
        return None
    if len(pts) > max_points:
        keep = np.sort(rng.choice(len(pts), max_points, replace=False))
        pts, col = pts[keep], col[keep]
        how += f", {max_points} drawn at random"
    return pts, col, how


# --------------------------------------------------------------------------------------------------
# The recording
# --------------------------------------------------------------------------------------------------


def _blueprint(rr):
    """The viewer's layout: the 3-D view, the photo and the render, the time series and the verdicts."""
    try:
        import rerun.blueprint as rrb

        return rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D: estimate, corrected, truth, map"),
            rrb.Vertical(rrb.Spatial2DView(origin="camera/photo", name="photo + matches"),
                         rrb.Spatial2DView(origin="camera/render", name="render at the estimate")),
            rrb.Vertical(rrb.TimeSeriesView(origin="confidence", name="confidence"),
                         rrb.TimeSeriesView(origin="state", name="decision, alert, blind"),
                         rrb.TimeSeriesView(origin="error", name="error / epsilon"),
                         rrb.TextLogView(origin="/", name="verdicts and events")),
        ), collapse_panels=False)
    except Exception:  # noqa: BLE001 - a blueprint is a convenience; the data is the recording
        return None


def _stream(rr, recording_id: str):
    rec = rr.RecordingStream("verf", recording_id=recording_id)
    rec.set_log_time_enabled(False)  # only the frame and time timelines
    return rec


def _relay_main(url: str, recording_id: str, name: str, calls, ready) -> None:
    """The live view's process: batches of log calls from the queue to a gRPC stream to the viewer at ``url``, until
    None, or until the run's process is gone (killed: nothing would tell this one otherwise)."""
    import multiprocessing as mp
    import queue
    import signal

    # Ctrl-C and a supervisor's SIGTERM reach the whole process group: the run handles them and ends this one itself,
    # after it has sent what it has (SIGKILL still ends it)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    rr = require_rerun()
    rec = _stream(rr, recording_id)
    rec.set_sinks(rr.GrpcSink(url), default_blueprint=_blueprint(rr))
    rec.send_recording_name(name)
    ready.set()
    parent = mp.parent_process()
    while True:
        try:
            batch = calls.get(timeout=RELAY_POLL_S)
        except queue.Empty:
            if parent is not None and not parent.is_alive():
                break
            continue
        except (EOFError, OSError):
            break
        if batch is None:  # the run ended
            break
        for call in batch:  # one frame's calls, its times first: a frame arrives whole or not at all
            if call[0] == "log":
                rec.log(call[1], call[2], static=call[3])
            else:
                rec.set_time(call[1], **call[2])
    try:
        rec.flush()
    except RuntimeError as e:  # the viewer closed or the network dropped
        print(f"warning: the live view at {url} was lost ({e}); the run and its files are not affected",
              file=sys.stderr, flush=True)
    rec.disconnect()


def _stop_relay(proc, calls, ready, url: str, dropped: int) -> list[str]:
    """End the relay: wait for it to have started (RELAY_START_S), give it LIVE_CLOSE_S to send what it holds, then
    kill it; -> warnings for the user."""
    import queue
    import time

    out = []
    if not ready.wait(RELAY_START_S) and proc.is_alive():
        proc.kill()
        proc.join()
        out.append(f"the live view's process for {url} did not start within {RELAY_START_S:g} s and was stopped; the "
                   "run and its files are not affected")
    deadline = time.monotonic() + LIVE_CLOSE_S
    while proc.is_alive() and time.monotonic() < deadline:
        try:
            calls.put(None, timeout=0.2)
            break
        except queue.Full:  # it is still taking frames: keep asking within the deadline
            continue
    proc.join(max(0.0, deadline - time.monotonic()))
    if proc.is_alive():
        proc.kill()
        proc.join()
        out.append(f"the live view at {url} did not finish sending within {LIVE_CLOSE_S:g} s of the run's end (the "
                   "viewer stopped answering) and was stopped; the run and its files are not affected")
    elif proc.exitcode and not out:
        out.append(f"the live view's process for {url} ended with exit code {proc.exitcode}; the run and its files "
                   "are not affected")
    if dropped:
        out.append(f"the live view fell behind and dropped {dropped} frames")
    calls.close()
    return out


class _LiveRelay:
    """The live view, sent from its own process. The Rerun SDK waits without end to flush to a viewer that accepts
    the connection and then stops answering (a stalled network, another service on the port), even when the stream
    is dropped; here that can stall only this process, which :meth:`close` stops after LIVE_CLOSE_S. The run hands
    it one batch of log calls per frame and never waits for it: when LIVE_QUEUE frames are waiting, a new frame is
    dropped whole (its time and its data together, so nothing is shown at another frame's time). A relay that is
    never closed is closed when it is collected or at exit."""

    def __init__(self, url: str, recording_id: str, name: str):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.url = url
        self.calls = ctx.Queue(maxsize=LIVE_QUEUE)
        self.calls.cancel_join_thread()  # exit never waits on a pipe the relay stopped reading
        self.ready = ctx.Event()
        self.batch: list = []
        self.dropped = 0
        self.closed = False
        try:
            self.proc = ctx.Process(target=_relay_main, args=(url, recording_id, name, self.calls, self.ready),
                                    daemon=True, name="verf-rerun-live")
            self.proc.start()
        except (AssertionError, OSError, RuntimeError) as e:  # a daemonic process may not start children, ...
            raise BackendUnavailableError(f"--rerun-connect {url}: the live view's process cannot start ({e})") from None
        self._finalizer = weakref.finalize(self, _stop_relay, self.proc, self.calls, self.ready, url, 0)

    def send(self, *call) -> None:
        self.batch.append(call)

    def end_batch(self) -> None:
        """Hand the calls since the last batch (a frame's, or the static ones) to the relay, or drop them whole."""
        import queue

        if not self.batch or self.closed:
            return
        batch, self.batch = self.batch, []
        try:
            self.calls.put_nowait(batch)
        except queue.Full:
            self.dropped += 1

    def close(self) -> list[str]:
        """Stop the relay (LIVE_CLOSE_S for what it still has to send); -> warnings for the user."""
        if self.closed:
            return []
        self.end_batch()
        self.closed = True
        self._finalizer.detach()
        return _stop_relay(self.proc, self.calls, self.ready, self.url, self.dropped)


class RerunLog:
    """A recording saved to ``path`` and/or streamed live to the viewer at ``live`` (a :func:`viewer_url`, from a
    process of its own: :class:`_LiveRelay`); log frames in order with :meth:`frame`, then :meth:`close`."""

    def __init__(self, path, intrinsics, epsilon: float, name: str = "verf", methods: Sequence[str] = (),
                 jpeg_quality: int | None = JPEG_QUALITY, live: str | None = None, t0: float | None = None,
                 encoded: dict | None = None):
        rr = require_rerun()
        if path is None and live is None:
            raise InvalidInputError("a Rerun recording needs a file, a live viewer, or both")
        self.jpeg_quality = jpeg_quality
        self.rr = rr
        self.path = None if path is None else Path(path)
        self.live = live
        self.intrinsics = intrinsics
        self.epsilon = float(epsilon)
        self.methods = tuple(methods)
        recording_id = str(uuid.uuid4())  # two recordings never merge in a viewer
        self.rec = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec = _stream(rr, recording_id)
            self.rec.save(str(self.path), default_blueprint=_blueprint(rr))
            self.rec.send_recording_name(name)
        self._relay = None if live is None else _LiveRelay(live, recording_id, name)
        self.t0: float | None = t0
        """The zero of the ``time`` timeline (the run's first frame); None: the first frame logged."""
        self.encoded = {} if encoded is None else encoded
        """Images encoded last, by array: shared by the logs of one run (a file and a live view encode once)."""
        self.closed = False
        about = [f"# verf: {name}", "", f"epsilon {self.epsilon:g}; monitors: {', '.join(self.methods) or '-'}",
                 "", "Poses are world_from_cam in the OpenCV camera frame (x right, y down, z forward)."]
        self.log("run/about", rr.TextDocument("\n".join(about), media_type=rr.MediaType.MARKDOWN), static=True)
        self._send_live()

    def log(self, path: str, what, static: bool = False) -> None:
        if self.rec is not None:
            self.rec.log(path, what, static=static)
        if self._relay is not None:
            self._relay.send("log", path, what, static)

    def _send_live(self) -> None:
        """Send what was logged since the last call to the live view now, as one batch (a frame, or static data)."""
        if self._relay is not None:
            self._relay.end_batch()

    def _set_time(self, timeline: str, **value) -> None:
        if self.rec is not None:
            self.rec.set_time(timeline, **value)
        if self._relay is not None:
            self._relay.send("time", timeline, value)

    # static ------------------------------------------------------------------------------------------
    def map_points(self, scene_map, poses: Sequence[np.ndarray], cloud=None) -> str:
        """Log the map's point cloud at world/map (``cloud``: map_cloud's answer, made already); -> how it was made
        (or why there is none)."""
        rr = self.rr
        if cloud is None:
            cloud = map_cloud(scene_map, self.intrinsics, [p for p in poses if p is not None])
        if cloud is None:
            how = f"no point cloud: the map ({type(scene_map).__name__}) has neither Gaussians nor render_depth"
        else:
            pts, col, how = cloud
            self.log("world/map", rr.Points3D(pts, colors=col, radii=rr.Radius.ui_points(1.5)), static=True)
        self.log("world/map/about", rr.TextDocument(how), static=True)
        self._send_live()
        return how

    def paths(self, named: Mapping[str, Sequence]) -> None:
        """Static LineStrips3D of whole trajectories (poses or None) at world/path/NAME."""
        rr = self.rr
        colours = {"estimate": (255, 160, 0), "truth": (0, 200, 0), "corrected": (0, 160, 255)}
        for name, poses in named.items():
            c = np.array([np.asarray(T, float)[:3, 3] for T in poses if T is not None])
            if len(c) >= 2:
                self.log(f"world/path/{name}", rr.LineStrips3D([c], colors=[colours.get(name, (200, 200, 200))]),
                         static=True)

    # per frame ---------------------------------------------------------------------------------------
    def _time(self, index: int, timestamp: float) -> None:
        self._send_live()  # anything logged since the last frame goes on its own, before this frame's time is set
        if self.t0 is None:
            self.t0 = float(timestamp)
        self._set_time("frame", sequence=int(index))
        self._set_time("time", duration=float(timestamp) - self.t0)

    def camera(self, entity: str, world_from_cam, colour) -> None:
        """Transform3D (world_from_cam) at ``entity`` and its frustum (Pinhole, RDF) at ``entity/cam``; cleared when
        ``world_from_cam`` is None."""
        rr = self.rr
        if world_from_cam is None:
            self._clear(entity, f"{entity}/cam")
            return
        T = np.asarray(world_from_cam, float)
        K = self.intrinsics
        self.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.log(f"{entity}/cam", rr.Pinhole(focal_length=[K.fx, K.fy], principal_point=[K.cx, K.cy],
                                             resolution=[K.width, K.height], camera_xyz=rr.ViewCoordinates.RDF,
                                             image_plane_distance=self._plane, color=colour))

    @property
    def _plane(self) -> float:
        return 2.0 * self.epsilon

    def _image(self, rgb: np.ndarray):
        hit = self.encoded.get(id(rgb))
        if hit is not None and hit[0] is rgb:  # the same photo or render, encoded for another log of this run
            return hit[1]
        img = self.rr.Image(rgb)
        img = img.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else img
        if len(self.encoded) >= 8:
            self.encoded.clear()
        self.encoded[id(rgb)] = (rgb, img)  # the array is kept with its id, so the id cannot be reused meanwhile
        return img

    def _clear(self, *entities: str) -> None:
        for e in entities:
            self.log(e, self.rr.Clear(recursive=False))

    def images(self, view: FrameView | None) -> None:
        """The photo and the render with their matches; what a frame lacks is cleared (not left from the last)."""
        rr = self.rr
        view = view or FrameView()
        if view.photo is not None:
            self.log("camera/photo", self._image(view.photo))
        else:
            self._clear("camera/photo")
        if view.render is not None:
            self.log("camera/render", self._image(view.render))
        else:
            self._clear("camera/render")
        if view.points is not None and len(view.points):
            self.log("camera/render/matches", rr.Points2D(view.points, colors=[(255, 60, 60)], radii=2.0))
            self.log("camera/photo/matches", rr.Points2D(view.points_sensor, colors=[(60, 255, 60)], radii=2.0))
            self.log("camera/photo/flow", rr.LineStrips2D(np.stack([view.points, view.points_sensor], 1),
                                                          colors=[(255, 255, 0)], radii=0.5))
        else:
            self._clear("camera/render/matches", "camera/photo/matches", "camera/photo/flow")

    def frame(self, result, view: FrameView | None = None, world_from_est=None, world_from_gt=None) -> None:
        """Log one frame: its FrameResult (verdicts, decision, alert and blind state), its view and poses."""
        rr = self.rr
        self._time(result.index, result.timestamp)
        self.images(view)
        for m, v in result.verdicts.items():
            self.log(f"confidence/{m}", rr.Scalars(float(v["confidence"])))
            if m == "verf-pnp" and v.get("offset_norm") is not None:
                self.log("error/pnp_offset_over_epsilon", rr.Scalars(float(v["offset_norm"]) / self.epsilon))
        if result.decision is not None:
            self.log("state/decision", rr.Scalars(DECISION_VALUE.get(result.decision, -1.0)))
        self.log("state/alert", rr.Scalars(float(result.alert)))
        self.log("state/blind", rr.Scalars(float(result.blind)))
        if result.true_error_over_epsilon is not None:
            self.log("error/true_over_epsilon", rr.Scalars(float(result.true_error_over_epsilon)))
        self.log("verdict", rr.TextLog(self._verdict_text(result), level=self._level(result)))
        for e in result.events:
            self.log("events", rr.TextLog(f"frame {result.index}: {e}",
                                          level="WARN" if e.endswith("raised") else "INFO"))
        self.camera("world/estimate", world_from_est, (255, 160, 0))
        self.camera("world/corrected", None if view is None else view.corrected_world_from_cam, (0, 160, 255))
        if world_from_gt is not None:
            self.camera("world/truth", world_from_gt, (0, 200, 0))
        self._send_live()  # the viewer gets the frame now, not with the next one

    @staticmethod
    def _level(result) -> str:
        if result.alert or result.decision == "reject":
            return "ERROR" if result.alert else "WARN"
        return "INFO" if result.decision == "accept" else "DEBUG"

    @staticmethod
    def _verdict_text(result) -> str:
        what = {"accept": "ACCEPT", "reject": "REJECT", "cannot-verify": "CANNOT VERIFY"}.get(result.decision or "",
                                                                                            result.status.upper())
        conf = ", ".join(f"{m} {v['confidence']:.3f}{'' if v['verified'] else ' (cannot verify)'}"
                         for m, v in result.verdicts.items())
        text = f"frame {result.index}: {what}" + (f" ({conf})" if conf else "") + f"; state {result.state}"
        if result.true_error_over_epsilon is not None:
            text += f"; true error {result.true_error_over_epsilon:.2f} epsilon"
        if result.reason:
            text += f"; {result.reason}"
        return text

    def spans(self, summary: Mapping[str, Any]) -> None:
        """The run's alert and blind spans, a static text document at run/summary."""
        from verf.monitoring.report import MAX_SPANS_LISTED

        lines = [f"# {summary.get('run', 'run')}", "",
                 f"{summary.get('frames')} frames: {summary.get('frames_checked')} checked, "
                 f"{summary.get('frames_skipped')} skipped, {summary.get('frames_without_estimate')} without an estimate", ""]
        for key, title in (("alert_spans", "Alert spans"), ("blind_spans", "Blind spans"),
                           ("estimate_gaps", "Frames without an estimate")):
            spans = summary.get(key) or []
            listed = ", ".join(f"{a['first_frame']}-{a['last_frame']}" for a in spans[:MAX_SPANS_LISTED])
            more = f", and {len(spans) - MAX_SPANS_LISTED} more (summary.json)" if len(spans) > MAX_SPANS_LISTED else ""
            lines.append(f"{title} (frames): " + (listed + more if spans else "none"))
        self.log("run/summary", self.rr.TextDocument("\n".join(lines), media_type=self.rr.MediaType.MARKDOWN),
                 static=True)
        self._send_live()

    def close(self) -> None:
        """Flush and close the file (its footer written): the recording is then complete. A live view that was lost
        or stopped answering is said on stderr; the run and the file are not affected."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.rec is not None:
                self.rec.flush()
                self.rec.disconnect()
        finally:
            if self._relay is not None:
                for warning in self._relay.close():
                    print(f"warning: {warning}", file=sys.stderr)


def cloud_poses(run) -> Sequence:
    """The poses a run's map cloud is drawn from: the truth where the run has it, else the estimate."""
    truth = run.world_from_gt
    return truth if truth is not None and any(T is not None for T in truth) else run.world_from_est


class RunLog(RerunLog):
    """A recording of a recorded run: the map cloud and the paths first, then frames in order."""

    def __init__(self, path, run, scene_map, methods: Sequence[str] = (), live: str | None = None, cloud=None,
                 encoded: dict | None = None):
        super().__init__(path, run.intrinsics, run.epsilon, name=run.name or "run", methods=methods, live=live,
                         t0=float(run.timestamps[0]) if len(run) else None, encoded=encoded)
        try:
            self.run = run
            self.scene_map = scene_map
            self.true_error = run.true_errors()[0]
            self.map_points(scene_map, cloud_poses(run), cloud=cloud)
            truth = run.world_from_gt
            self.paths({"estimate": run.world_from_est, **({"truth": truth} if truth is not None else {})})
            self._send_live()
        except BaseException:
            self.close()  # the file and the live view's process, not left open
            raise

    def photo_view(self, i: int, image=None) -> FrameView:
        """The photo of frame i alone (``image``: already loaded), as a frame without an estimate and the live view of
        a real-time replay show it; an unreadable photo: none."""
        try:
            return FrameView(photo=_u8(self.run.images.load(i) if image is None else image))
        except InvalidInputError:
            return FrameView()

    def view_without_matches(self, i: int) -> FrameView | None:
        """The photo and the render at the estimate of frame i (no matches: they are the monitors')."""
        from verf.maps.base import render_checked

        T = self.run.world_from_est[i]
        photo = self.photo_view(i).photo  # none for a frame that cannot be read (the run said why)
        render = None if T is None else _u8(render_checked(self.scene_map, self.run.intrinsics, T, "estimate"))
        return FrameView(photo=photo, render=render)

    def frame(self, result, view: FrameView | None = None, world_from_est=None, world_from_gt=None) -> None:
        i = result.index
        gt = self.run.world_from_gt[i] if self.run.world_from_gt is not None else None
        if view is None and result.status == "no-estimate":  # nothing was checked, but the photo is there
            view = self.photo_view(i)
        if result.true_error_over_epsilon is None and np.isfinite(self.true_error[i]):
            from dataclasses import replace  # the run's runner fills the truth in later: show it now

            result = replace(result, true_error_over_epsilon=float(self.true_error[i] / self.run.epsilon))
        super().frame(result, view, self.run.world_from_est[i], gt)

    def finish(self, summary: Mapping[str, Any]) -> None:
        self.spans(summary)


@contextmanager
def open_run_logs(path, run, scene_map, methods: Sequence[str], out=None, tmp=None,
                  live: str | None = None) -> Iterator[tuple[RunLog | None, RunLog | None]]:
    """(a RunLog to the file ``path``, a RunLog live to the viewer ``live``), either None when not asked for, closed on
    leaving; the map's point cloud is made once for both. With ``out`` and ``tmp`` (a run folder being written in a
    temporary folder, ``verf.evaluation.report.run_folder``): a path inside ``out`` is written at its place in ``tmp``."""
    target = None if path is None else Path(path)
    if target is not None and out is not None and tmp is not None:
        p, o = target.resolve(), Path(out).resolve()
        if p == o:
            raise InvalidInputError(f"--rerun {path}: give a file (e.g. {Path(out) / 'run.rrd'}), not the run folder")
        if p.is_relative_to(o):
            target = Path(tmp) / p.relative_to(o)
    if target is not None and target.is_dir():
        raise InvalidInputError(f"--rerun {path} is a folder; give a file name ending in .rrd")
    cloud = map_cloud(scene_map, run.intrinsics, [p for p in cloud_poses(run) if p is not None])
    file_log = live_log = None
    encoded: dict = {}
    try:
        file_log = None if target is None else RunLog(target, run, scene_map, methods, cloud=cloud, encoded=encoded)
        live_log = None if live is None else RunLog(None, run, scene_map, methods, live=live, cloud=cloud,
                                                    encoded=encoded)
        yield file_log, live_log
    finally:
        try:
            if file_log is not None:
                file_log.close()
        finally:
            if live_log is not None:
                live_log.close()


def log_check(path, image, world_from_est, intrinsics, epsilon: float, scene_map, verdicts: Mapping,
              observer=None, deciding: Sequence | None = None, live: str | None = None) -> Path | None:
    """A recording of one `verf check`: the photo, the render at the estimate, the consistent matches (from
    ``observer.observe``, a monitor's observation of the frame, when given), every verdict ({method: Verdict}), and
    the estimate and corrected poses beside the map's point cloud, all at frame 0. ``deciding``: the verdicts that
    decide (all of them when None): accept when all accept, cannot verify when none verified, else reject. ``path``
    None with ``live`` (a viewer_url): sent to the viewer only."""
    from verf.monitoring.frames import FrameResult, verdict_record

    T = np.asarray(world_from_est, float)
    log = RerunLog(path, intrinsics, epsilon, name="check", methods=tuple(verdicts), live=live)
    try:
        log.map_points(scene_map, [T])
        observations = {}
        if observer is not None:
            observations["obs"] = observer.observe(image, T, intrinsics, float(epsilon), scene_map)
        view = view_of(image, observations, verdicts)
        if view.render is None:
            from verf.maps.base import render_checked

            view.render = _u8(render_checked(scene_map, intrinsics, T, "estimate"))
        records = {m: verdict_record(v) for m, v in verdicts.items()}
        deciding = list(verdicts.values()) if deciding is None else list(deciding)
        accepted = all(v.accepted for v in deciding)
        verified = any(v.verified for v in deciding)
        reason = next((f"{m}: {v.reason}" for m, v in verdicts.items() if v.reason), None)
        result = FrameResult(index=0, timestamp=0.0, status="checked", verdicts=records, reason=reason,
                             decision="accept" if accepted else ("reject" if verified else "cannot-verify"))
        log.frame(result, view, T)
        log.log("verdicts", log.rr.TextDocument("\n\n".join(v.summary() for v in verdicts.values())), static=True)
    finally:
        log.close()
    return None if path is None else Path(path)
