"""Monitoring a recorded run: frames checked in a process pool (order kept), or replayed in real time.

Batch mode: every frame with an estimate is checked; workers receive the map, the camera and the
image source once, then frame indices. At most ``2 x workers`` frames are in flight, and the
verdicts return in frame order to the parent, where the alert rule runs.

Real-time mode replays the run at its recorded time stamps into a :class:`RealtimeMonitor` (one
check at a time, like a live node), so the frames it skips are the ones this machine could not
keep up with.
"""

from __future__ import annotations

import bisect
import multiprocessing as mp
import os
import sys
import time
from collections import deque
from contextlib import closing
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from verf.errors import InvalidImageError, VerfError
from verf.monitoring.frames import FrameChecker, FrameResult, MonitoringConfig
from verf.monitoring.recorded import RecordedRun
from verf.monitoring.stream import RealtimeMonitor, RunRecorder, TrajectoryMonitor
from verf.progress import progress_bar

_W: dict = {}


def _resolve_map(spec):
    if isinstance(spec, str):
        from verf.io import load_map

        return load_map(spec)
    return spec


def _init(map_spec, intrinsics, epsilon, config, images, capture: bool = False) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch = sys.modules.get("torch")  # only if a backend already loaded it: importing torch costs seconds
    if torch is not None:
        torch.set_num_threads(1)
    try:
        checker = FrameChecker(_resolve_map(map_spec), intrinsics, epsilon, config)
    except VerfError as e:  # a map that cannot be loaded: raised by the first frame's task, in the caller's process
        _W.update(setup_error=e)
        return
    _W.update(checker=checker, images=images, capture=None)
    if capture:  # --rerun: the checker runs as it is; its monitors leave what the recording shows
        from verf.monitoring.rerun_log import ViewCapture

        _W["capture"] = ViewCapture(_W["checker"])


def _init_worker(*args) -> None:
    """A pool worker's setup: Ctrl-C reaches the whole process group, and the parent, not each worker, handles it
    (it stops the workers), so that one Ctrl-C is one line, not a traceback per worker."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init(*args)


def _stop_workers(ex: ProcessPoolExecutor) -> None:
    """Stop a pool now: queued frames cancelled, and the frames being checked abandoned, their workers terminated
    (an interrupted run discards them). Python 3.14's ``terminate_workers`` does this; before it, the pool's own
    process table is the only handle on its workers."""
    ex.shutdown(wait=False, cancel_futures=True)
    terminate = getattr(ex, "terminate_workers", None)
    if terminate is not None:
        terminate()
    else:
        for proc in list((getattr(ex, "_processes", None) or {}).values()):
            if proc.is_alive():
                proc.terminate()
    ex.shutdown(wait=True)


def _check(task):
    if "setup_error" in _W:
        raise _W["setup_error"]
    i, T = task
    t0 = time.perf_counter()
    view = None
    try:
        image = _W["images"].load(i)
        if _W["capture"] is not None:  # the same check, and the render, consistent matches and corrected pose
            (verdicts, fused, gate), view = _W["capture"].check(image, T)
        else:
            verdicts, fused, gate = _W["checker"].check(image, T)
    except InvalidImageError as e:  # a corrupt file, or a frame of another size: this frame, not the run, fails
        verdicts, fused, gate = _unusable(_W["checker"], f"{frame_name(_W['images'], i)}: {e}")
    return i, verdicts, fused, gate, time.perf_counter() - t0, view


def frame_name(images, i: int) -> str:
    """The frame's file where the images come from files, else its index."""
    name = getattr(images, "name", None)
    return name(i) if callable(name) else f"frame {i}"


def _unusable(checker: FrameChecker, why: str) -> tuple[dict, dict | None, str]:
    """Every monitor's record for a frame that cannot be checked (as a dead camera's frame is): cannot verify, with
    the reason, so that the run goes on and the blind state counts it."""
    from verf.monitoring.frames import verdict_record
    from verf.monitors.base import unverified

    reason = f"cannot verify: the frame cannot be used ({why})"
    verdicts = {m: verdict_record(unverified(m, checker.epsilon, reason, mon.config.cutoff))
                for m, mon in checker.monitors.items()}
    safe = checker.config.fuse is not None or checker.config.decide_by == "safe"
    fused = verdict_record(unverified("verf-fused-safe", checker.epsilon, reason, 0.5)) if safe else None
    return verdicts, fused, reason


def _ordered(run: RecordedRun, config: MonitoringConfig, workers: int, capture: bool = False):
    """Yield (index, verdicts, fused, gate, seconds, view) in frame order, for frames with an estimate; view (a
    rerun_log.FrameView) only with ``capture``."""
    tasks = [(i, T) for i, T in enumerate(run.world_from_est) if T is not None]
    args = (run.map_spec, run.intrinsics, run.epsilon, config, run.images, capture)
    if workers == 1 or len(tasks) < 4:
        _init(*args)
        try:
            for t in tasks:
                yield _check(t)
        finally:
            _W.clear()
        return
    # spawn, not fork: a forked child can deadlock on thread pools (OpenBLAS, OpenCV) the parent started.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                             initargs=args) as ex:
        pending: deque = deque()
        it = iter(tasks)
        for t in it:
            pending.append(ex.submit(_check, t))
            if len(pending) >= 2 * workers:
                break
        try:
            while pending:
                res = pending.popleft().result()  # a worker's VerfError (its setup's included) is raised here
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(ex.submit(_check, nxt))
                yield res
        except BaseException:  # an error, Ctrl-C, SIGTERM, or the caller closing the run: the pool stops now
            _stop_workers(ex)
            raise


def monitor_run(run: RecordedRun, config: MonitoringConfig = MonitoringConfig(), workers: int = 0,
                progress: bool = True, on_frame=None) -> list[FrameResult]:
    """Check every frame of a recorded run; results in frame order, with the truth filled in when known.

    ``on_frame(result, view)``, when given, is called on each frame in order as it is decided (before the truth is
    filled in), with its rerun_log.FrameView (None for a frame without an estimate), e.g. ``RunLog.frame``."""
    workers = workers or os.cpu_count() or 1
    rec = RunRecorder(config)
    results: list[FrameResult] = []
    bar = progress_bar(total=len(run), desc=f"monitor {run.name}", unit="frame", disable=not progress, dynamic_ncols=True)
    try:
        nxt = 0
        def add(result, view=None):
            results.append(result)
            if on_frame is not None:
                on_frame(result, view)
            bar.update()

        # closed, and so its pool shut down, however the loop ends (not when the interpreter exits)
        with closing(_ordered(run, config, workers, capture=on_frame is not None)) as checked:
            for i, verdicts, fused, gate, secs, view in checked:
                while nxt < i:  # frames without an estimate before this one
                    add(_missing(rec, run, nxt))
                    nxt += 1
                add(rec.record(float(run.timestamps[i]), verdicts, fused, gate, run.world_from_est[i], latency_s=secs,
                               index=i), view)
                nxt = i + 1
        while nxt < len(run):
            add(_missing(rec, run, nxt))
            nxt += 1
    finally:
        bar.close()
    add_truth(run, results)
    return results


def _missing(rec: RunRecorder, run: RecordedRun, i: int) -> FrameResult:
    reason = (run.missing_reason[i] if run.missing_reason else None) or "no estimate"
    return rec.skip(float(run.timestamps[i]), "no-estimate", reason, index=i)


def replay_realtime(run: RecordedRun, config: MonitoringConfig, budget_s: float, max_queue: int = 1,
                    speed: float = 1.0, progress: bool = True, on_frame=None) -> tuple[list[FrameResult], dict]:
    """Feed the run at its time stamps (times ``1/speed``) to a RealtimeMonitor; -> results and stats.

    ``on_frame(result, image)``, when given, is called on each frame in frame order as it is decided, before the truth
    is filled in: a checked or skipped frame with the photo it was given (None for a frame without an estimate, sent
    once every frame before it is decided, so that its alert and blind state are final)."""
    mon = TrajectoryMonitor(_resolve_map(run.map_spec), run.intrinsics, run.epsilon, config)
    rt = RealtimeMonitor(mon, budget_s, max_queue)
    out: list[FrameResult] = []
    missing: dict[int, FrameResult] = {}
    unusable: dict[int, str] = {}
    bar = progress_bar(total=len(run), desc=f"real-time {run.name}", unit="frame", disable=not progress, dynamic_ncols=True)
    t_start = time.perf_counter()
    t0 = float(run.timestamps[0])
    seq_to_frame: list[int] = []
    photos: dict[int, np.ndarray] = {}  # with on_frame: the photos of the frames still being checked
    waiting: deque = deque()  # with on_frame: (frame without an estimate, frames submitted before it)

    def emit_waiting() -> None:
        while waiting and waiting[0][1] <= len(out):  # every frame submitted before it is decided: out[-1] is the last
            r = waiting.popleft()[0]
            if out:
                r.alert, r.blind = out[-1].alert, out[-1].blind
            on_frame(r, None)

    def decided(results: list[FrameResult]) -> None:
        for r in results:  # the realtime monitor numbered its own submissions: map back to frame indices
            r.index = seq_to_frame[r.index]
            if r.index in unusable and r.status == "checked":  # the blank stand-in's reason replaced by the real one
                r.reason = unusable[r.index]
                for record in (*r.verdicts.values(), *([r.fused] if r.fused else [])):
                    record["reason"] = unusable[r.index]
            out.append(r)
            if on_frame is not None:
                on_frame(r, photos.pop(r.index, None))
                emit_waiting()
        bar.update(len(results))

    for i in range(len(run)):
        due = (float(run.timestamps[i]) - t0) / speed
        wait = due - (time.perf_counter() - t_start)
        if wait > 0:
            time.sleep(wait)
        T = run.world_from_est[i]
        if T is None:
            missing[i] = FrameResult(index=i, timestamp=float(run.timestamps[i]), status="no-estimate",
                                     reason=run.missing_reason[i] if run.missing_reason else "no estimate")
            if on_frame is not None:
                waiting.append((missing[i], len(seq_to_frame)))
                emit_waiting()
            continue
        try:
            image = run.images.load(i)
            if image.shape[:2] != run.intrinsics.shape:
                raise InvalidImageError(f"it is {image.shape[1]}x{image.shape[0]}, the camera "
                                        f"{run.intrinsics.width}x{run.intrinsics.height}")
            if on_frame is not None:
                photos[i] = image
        except InvalidImageError as e:  # this frame, not the replay, fails: checked as a dead camera's blank frame,
            # which the sensor gate refuses (cannot verify, counted by the blind state), and said so below
            unusable[i] = f"cannot verify: the frame cannot be used ({frame_name(run.images, i)}: {e})"
            image = np.zeros((*run.intrinsics.shape, 3), np.float32)
        rt.submit(float(run.timestamps[i]), image, T)
        seq_to_frame.append(i)
        decided(rt.results())
    decided(rt.close())
    if on_frame is not None:
        emit_waiting()
    bar.update(len(run) - bar.n)
    bar.close()
    indices = [x.index for x in out]  # in frame order
    for i, r in missing.items():  # no estimate: the state is that of the decided frame before
        k = bisect.bisect_left(indices, i)
        if k:
            r.alert, r.blind = out[k - 1].alert, out[k - 1].blind
    out.extend(missing.values())
    out.sort(key=lambda r: r.index)
    add_truth(run, out)
    stats = {"budget_s": budget_s, "max_queue": max_queue, "speed": speed, "max_queue_seen": rt.max_queue_seen,
             "wall_s": time.perf_counter() - t_start}
    return out, stats


def add_truth(run: RecordedRun, results: list[FrameResult]) -> None:
    pos, rot = run.true_errors()
    for r in results:
        if np.isfinite(pos[r.index]):
            r.true_error = float(pos[r.index])
            r.true_error_over_epsilon = float(pos[r.index] / run.epsilon)
            r.true_rotation_error_deg = float(rot[r.index])
        T = run.world_from_est[r.index]
        if r.position_est is None and T is not None:
            r.position_est = [float(x) for x in np.asarray(T)[:3, 3]]


def monitor_to_folder(run: RecordedRun, config: MonitoringConfig, out, workers: int = 0, command: str = "",
                      overwrite: bool = False, realtime_budget_s: float | None = None, max_queue: int = 1,
                      speed: float = 1.0, progress: bool = True, rerun=None, rerun_live: str | None = None) -> dict:
    """Monitor a run and write its folder (frames.jsonl, frames.csv, summary.json, timeline.png, report.md).

    ``rerun``: also write a Rerun recording of the run to this .rrd path (verf.monitoring.rerun_log; a path inside
    ``out`` is written with the folder). ``rerun_live``: also stream it, frame by frame as each is decided, to the
    Rerun viewer at this address (``rerun_log.viewer_url``). In real time (``realtime_budget_s``) the file is written
    after the replay, with the render at each estimate, and the live view is sent during it without that render
    (drawing it would take time from the checks being timed). -> the summary (also in summary.json), with 'score'
    and 'bar' when the run has ground truth.
    """
    from dataclasses import asdict

    from verf.evaluation.machine import machine_info
    from verf.evaluation.provenance import MONITORING, provenance, relative_paths
    from verf.evaluation.report import run_folder
    from verf.monitoring import report as rep
    from verf.monitoring.scoring import bar_room_drift, has_room_drift_phases, run_summary, score_run

    t0 = time.perf_counter()
    rt_stats = None
    with run_folder(out, overwrite=overwrite) as tmp, _rerun_logs(rerun, rerun_live, run, config, out, tmp) as (
            file_log, live_log):
        logs = [g for g in (file_log, live_log) if g is not None]
        if realtime_budget_s is not None:
            live = None if live_log is None else (lambda r, image: live_log.frame(r, live_log.photo_view(r.index, image)))
            results, rt_stats = replay_realtime(run, config, realtime_budget_s, max_queue, speed, progress,
                                                on_frame=live)
            if file_log is not None:  # after the replay, so as not to slow it: photo and render, no matches
                for r in results:
                    file_log.frame(r, file_log.view_without_matches(r.index))
        else:
            on_frame = None if not logs else (lambda r, view: [g.frame(r, view) for g in logs])
            results = monitor_run(run, config, workers, progress, on_frame=on_frame)
        summary = run_summary(results, run.epsilon, run.events)
        cfg = asdict(config)
        cfg.pop("fuse", None)
        cfg["fuse"] = None if config.fuse is None else getattr(config.fuse, "__qualname__", repr(config.fuse))
        summary.update(run=run.name, source=relative_paths(run.source), units=run.units, notes=run.notes, config=cfg,
                       command=relative_paths(command), provenance=provenance(MONITORING),
                       machine=machine_info(), wall_s=time.perf_counter() - t0,
                       workers=1 if realtime_budget_s is not None else (workers or os.cpu_count() or 1),
                       realtime=rt_stats, intrinsics=run.intrinsics.to_dict())
        score = score_run(results, run.epsilon, run.events, config.alert.blind_after)
        bar = bar_room_drift(score) if score is not None and has_room_drift_phases(run.events) else None
        summary["score"], summary["bar"] = score, bar
        rep.write_jsonl(results, tmp / "frames.jsonl")
        rep.write_frames_csv(results, config.methods, tmp / "frames.csv")
        rep.write_json_strict(summary, tmp / "summary.json")
        rep.plot_timeline(results, config.methods, run.epsilon, run.units, tmp / "timeline.png",
                          f"verf monitor: {run.name} ({len(results)} frames, epsilon {run.epsilon:g} {run.units})".strip(),
                          run.events)
        (tmp / "report.md").write_text(rep.report_markdown(summary, score, bar, command, summary["machine"]))
        for g in logs:
            g.finish(summary)
    summary["results"] = results
    return summary


def _rerun_logs(path, live: str | None, run: RecordedRun, config: MonitoringConfig, out, tmp):
    """A context: (the run's RunLog to the file ``path``, its RunLog live to the viewer ``live``), each None when not
    asked for (rerun_log.open_run_logs), closed on leaving."""
    from contextlib import nullcontext

    if path is None and live is None:
        return nullcontext((None, None))
    from verf.monitoring.rerun_log import open_run_logs

    return open_run_logs(path, run, _resolve_map(run.map_spec), config.methods, out, tmp, live=live)
