"""The streaming API: a monitor a ROS node (or any loop) calls frame by frame.

``TrajectoryMonitor.update(timestamp, image, world_from_est)`` checks one frame with the chosen
monitors and returns a :class:`FrameResult` with the verdicts, the frame's decision and the alert
state. It blocks for the checks (a few hundred ms on one CPU core for 504x378).

``RealtimeMonitor`` wraps it for live use: ``submit`` never blocks, a worker thread checks the
newest frames, and a bounded queue (``max_queue``) plus a per-frame budget decide what is skipped
when the checks fall behind the camera. Skipped frames come back as results with
``status='skipped'`` and the reason, in frame order: nothing is dropped silently and nothing
queues without bound.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import numpy as np

from verf.camera import Intrinsics
from verf.errors import InvalidInputError, VerfError
from verf.monitoring.alerts import AlertTracker
from verf.monitoring.frames import FrameChecker, FrameResult, MonitoringConfig, decide, first_reason
from verf.poses import check_pose


def _timestamp(t) -> float:
    try:
        ts = float(t)
    except (TypeError, ValueError):
        raise InvalidInputError(f"timestamp must be a number of seconds, got {t!r}") from None
    if not math.isfinite(ts):
        raise InvalidInputError(f"timestamp must be finite, got {t!r}")
    return ts


class RunRecorder:
    """The deciding half of a monitor: verdicts of frames, in order -> decisions and alert state.

    Used by TrajectoryMonitor, and on its own in the parent process when workers do the checks.
    """

    def __init__(self, config: MonitoringConfig = MonitoringConfig()):
        self.config = config
        self.tracker = AlertTracker(config.alert)
        self._index = 0
        self._lock = threading.Lock()

    def record(self, timestamp: float, verdicts: dict, fused: dict | None, gate_reason: str | None,
               world_from_cam: np.ndarray, latency_s: float | None = None, index: int | None = None) -> FrameResult:
        """Feed one checked frame's verdict records into the alert rule."""
        decision = decide(verdicts, self.config.decide_by, fused)
        reason = gate_reason or (first_reason(verdicts, list(verdicts)) if decision == "cannot-verify" else None)
        with self._lock:
            st = self.tracker.update(decision)
            return FrameResult(index=self._next_index(index), timestamp=float(timestamp), status="checked",
                               decision=decision, verdicts=verdicts, fused=fused, alert=st.alert, blind=st.blind,
                               events=st.events, reason=reason, latency_s=latency_s,
                               position_est=[float(x) for x in np.asarray(world_from_cam)[:3, 3]])

    def skip(self, timestamp: float, status: str, reason: str, world_from_cam: np.ndarray | None = None,
             index: int | None = None) -> FrameResult:
        """Record a frame that was not checked ('skipped' or 'no-estimate'); the alert state carries over."""
        ts = _timestamp(timestamp)
        with self._lock:
            st = self.tracker.update(None)
            pos = None if world_from_cam is None else [float(x) for x in np.asarray(world_from_cam)[:3, 3]]
            return FrameResult(index=self._next_index(index), timestamp=ts, status=status, alert=st.alert, blind=st.blind,
                               reason=reason, position_est=pos)

    def _next_index(self, index: int | None) -> int:
        i = self._index if index is None else int(index)
        self._index = i + 1
        return i

    @property
    def alert(self) -> bool:
        return self.tracker.alert

    @property
    def blind(self) -> bool:
        return self.tracker.blind


class TrajectoryMonitor:
    """Checks a run frame by frame and keeps its alert and blind state.

    Args:
        scene_map: Anything with ``render(intrinsics, world_from_cam)`` (a verf map).
        intrinsics: The camera, :class:`verf.Intrinsics`.
        epsilon: Position tolerance, in the map's units.
        config: Monitors, decision rule and alert rule.
        cam_from_body: Optional 4x4: when the estimator publishes the body pose (world_from_body),
            the camera pose is world_from_body @ inv(cam_from_body). None: the estimate is already
            world_from_cam (OpenCV camera frame; the ROS optical frame is the same).
    """

    def __init__(self, scene_map, intrinsics: Intrinsics, epsilon: float, config: MonitoringConfig = MonitoringConfig(),
                 cam_from_body: np.ndarray | None = None):
        self.config = config
        self.checker = FrameChecker(scene_map, intrinsics, epsilon, config)
        self.epsilon = self.checker.epsilon
        self.recorder = RunRecorder(config)
        self.body_from_cam = None if cam_from_body is None else np.linalg.inv(check_pose(cam_from_body, "cam_from_body"))

    def world_from_cam(self, world_from_est: np.ndarray) -> np.ndarray:
        """The estimate as world_from_cam (applies cam_from_body when given)."""
        T = check_pose(world_from_est, "world_from_est")
        return T if self.body_from_cam is None else T @ self.body_from_cam

    def update(self, timestamp: float, image: np.ndarray, world_from_est: np.ndarray, index: int | None = None) -> FrameResult:
        """Check one frame; returns its result with the alert state after it. ``index`` defaults to a running count."""
        ts = _timestamp(timestamp)
        T = self.world_from_cam(world_from_est)
        t0 = time.perf_counter()
        verdicts, fused, gate = self.checker.check(image, T)
        return self.recorder.record(ts, verdicts, fused, gate, T, latency_s=time.perf_counter() - t0, index=index)

    def skip(self, timestamp: float, status: str, reason: str, world_from_cam: np.ndarray | None = None,
             index: int | None = None) -> FrameResult:
        """Record a frame that was not checked ('skipped' or 'no-estimate'); the alert state carries over."""
        return self.recorder.skip(timestamp, status, reason, world_from_cam, index)

    @property
    def alert(self) -> bool:
        return self.recorder.alert

    @property
    def blind(self) -> bool:
        return self.recorder.blind


class RealtimeMonitor:
    """Live use: ``submit`` returns at once; a worker thread checks frames within a per-frame budget.

    A frame is skipped (and reported) when it waited in the queue longer than ``budget_s`` before
    its check could start, or when the queue already held ``max_queue`` frames (the oldest waiting
    frame is dropped for the newest). ``results()`` returns finished results in frame order.

    Args:
        monitor: The TrajectoryMonitor that does the checks and keeps the alert state.
        budget_s: Per-frame budget, seconds: how stale a frame may get before it is not worth checking.
        max_queue: Most frames waiting for a check (>= 1).
    """

    def __init__(self, monitor: TrajectoryMonitor, budget_s: float, max_queue: int = 1):
        if not (isinstance(budget_s, (int, float)) and math.isfinite(budget_s) and budget_s > 0):
            raise InvalidInputError(f"budget_s must be a positive number of seconds, got {budget_s!r}")
        if not isinstance(max_queue, int) or max_queue < 1:
            raise InvalidInputError(f"max_queue must be a whole number >= 1, got {max_queue!r}")
        self.monitor = monitor
        self.budget_s = float(budget_s)
        self.max_queue = max_queue
        self._queue: deque = deque()
        self._done: dict[int, FrameResult] = {}
        self._next_out = 0
        self._seq = 0
        self._cv = threading.Condition()
        self._closed = False
        self._busy = False
        self._error: BaseException | None = None
        self.max_queue_seen = 0
        self._thread = threading.Thread(target=self._work, name="verf-realtime", daemon=True)
        self._thread.start()

    def submit(self, timestamp: float, image: np.ndarray, world_from_est: np.ndarray) -> None:
        """Hand over a frame; never blocks on a check."""
        ts = _timestamp(timestamp)
        with self._cv:
            if self._closed:
                raise InvalidInputError("this RealtimeMonitor is closed; make a new one")
            if len(self._queue) >= self.max_queue:
                seq, t_old, _, T_old, _ = self._queue.popleft()
                self._finish(seq, self.monitor.skip(t_old, "skipped", f"queue full ({self.max_queue} waiting): "
                                                    "the monitor fell behind, the newest frame replaces it", index=seq))
            self._queue.append((self._seq, ts, image, world_from_est, time.perf_counter()))
            self._seq += 1
            self.max_queue_seen = max(self.max_queue_seen, len(self._queue))
            self._cv.notify_all()

    def _finish(self, seq: int, result: FrameResult) -> None:
        self._done[seq] = result

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._closed:
                    self._cv.wait()
                if not self._queue and self._closed:
                    return
                seq, ts, image, T, t_in = self._queue.popleft()
                self._busy = True
            waited = time.perf_counter() - t_in
            try:
                if waited > self.budget_s:
                    r = self.monitor.skip(ts, "skipped", f"waited {1e3 * waited:.0f} ms for a check, over the "
                                          f"{1e3 * self.budget_s:.0f} ms budget", index=seq)
                else:
                    r = self.monitor.update(ts, image, T, index=seq)
                    r.latency_s = (r.latency_s or 0.0) + waited
            except VerfError as e:  # a bad frame must not kill the live thread; it is reported instead
                r = self.monitor.skip(ts, "skipped", f"bad frame: {type(e).__name__}: {e}", index=seq)
            except BaseException as e:  # a bug: hand it to the caller at the next results()
                with self._cv:
                    self._error = e
                    self._closed = True
                    self._cv.notify_all()
                return
            with self._cv:
                self._finish(seq, r)
                self._busy = False
                self._cv.notify_all()

    def results(self) -> list[FrameResult]:
        """Finished results not yet returned, in frame order (stops at the first frame still pending)."""
        out = []
        with self._cv:
            if self._error is not None:
                raise self._error
            while self._next_out in self._done:
                out.append(self._done.pop(self._next_out))
                self._next_out += 1
        return out

    def close(self, timeout_s: float | None = None) -> list[FrameResult]:
        """Finish the waiting frames, stop the thread and return the remaining results in order."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout_s)
        return self.results()
