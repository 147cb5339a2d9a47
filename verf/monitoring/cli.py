"""`verf monitor OUT`: monitor a recorded run (an image folder + TUM trajectory, a posed dataset (TUM RGB-D
folder, COLMAP model, ...) + TUM trajectory, a ROS 1 / ROS 2 bag or an MCAP file, or a built-in drift run) and
write its run folder."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from verf.datasets.options import DatasetOptions
from verf.errors import InvalidInputError
from verf.folders import check_recording_path, check_run_folder


def _read_matrix(spec: str):
    """A 4x4 from a file (JSON or 16 numbers) or 16 comma/space-separated numbers."""
    import numpy as np

    from verf.io import read_pose
    from verf.poses import check_pose

    if Path(spec).is_file():
        from verf.errors import VerfError
        from verf.io import parse_json, read_text

        try:
            obj = parse_json(read_text(Path(spec), "--cam-from-body"), f"--cam-from-body {spec}")
        except VerfError:
            obj = None  # not JSON: read_pose reads it as 16 numbers, or says what is wrong
        if isinstance(obj, dict) and "cam_from_body" in obj:
            return check_pose(obj["cam_from_body"], f"cam_from_body in {spec}")
        return read_pose(spec)
    try:
        vals = [float(x) for x in spec.replace(",", " ").split()]
    except ValueError:
        raise InvalidInputError(f"--cam-from-body {spec!r}: give a file or 16 numbers (row-major 4x4)") from None
    if len(vals) != 16:
        raise InvalidInputError(f"--cam-from-body needs 16 numbers (row-major 4x4), got {len(vals)}")
    return check_pose(np.asarray(vals).reshape(4, 4), "cam_from_body")


def _refuse_unused(source: str | None, realtime: bool, **given) -> None:
    """Options the chosen source (scene, images, dataset or bag) or mode does not read, given a value other than
    their default: refused, not silently ignored (verf.cli.refuse_unused)."""
    from verf.cli import refuse_unused

    reads = {  # option: (its default, whether this source and mode read it, when it is read)
        "frames": (None, source in ("scene", "dataset"), "with --scene or --dataset"),
        "seed": (0, source == "scene", "with --scene"),
        "tolerance": (0.02, source != "scene", "with --images, --dataset or --bag (a built-in run pairs its own "
                                               "frames)"),
        "trajectory": (None, source in ("images", "dataset"), "with --images or --dataset (a bag holds its own "
                                                              "poses: --pose-topic)"),
        "image_topic": (None, source == "bag", "with --bag"),
        "pose_topic": (None, source == "bag", "with --bag"),
        "camera_info_topic": (None, source == "bag", "with --bag"),
        "budget_ms": (200.0, realtime, "with --realtime"),
        "max_queue": (1, realtime, "with --realtime"),
        "speed": (1.0, realtime, "with --realtime"),
        "workers": (0, not realtime, "in a replay that is not --realtime (the real-time monitor checks one frame at "
                                     "a time, as it comes)"),
    }
    refuse_unused({k: (v, *reads[k]) for k, v in given.items()})


def monitor(
    out: Annotated[Path, tyro.conf.arg(metavar="OUT")],
    /,
    scene: Literal["room-drift", "terrain-drift", "room-slow-drift", "room-hover", "room-intermittent",
                   "room-bad-map"] | None = None,
    images: Path | None = None,
    dataset: Path | None = None,
    trajectory: Path | None = None,
    bag: Path | None = None,
    image_topic: str | None = None,
    pose_topic: str | None = None,
    camera_info_topic: str | None = None,
    intrinsics: str | None = None,
    map: str | None = None,
    epsilon: float | None = None,
    ground_truth: Path | None = None,
    cam_from_body: str | None = None,
    tolerance: float = 0.02,
    methods: tuple[Literal["verf-light", "verf-pnp", "disparity"], ...] = ("verf-light", "verf-pnp"),
    decide_by: Literal["safe", "any", "all", "verf-light", "verf-pnp", "disparity"] = "safe",
    k: int = 2,
    n: int = 3,
    m: int = 2,
    blind_after: int = 2,
    max_estimate_gap: float | None = None,
    flow: Literal["dis", "dis-fast", "dis-ultrafast", "farneback"] = "dis",
    workers: int = 0,
    realtime: bool = False,
    budget_ms: float = 200.0,
    max_queue: int = 1,
    speed: float = 1.0,
    frames: int | None = None,
    data: DatasetOptions = DatasetOptions(),
    seed: int = 0,
    overwrite: bool = False,
    rerun: Path | None = None,
    rerun_connect: str | None = None,
) -> int:
    """Monitor a whole run: a verdict per frame, alerts when the estimate has left epsilon, a timeline plot.

    Give one source: --scene (a built-in drift run with known truth), --images with --trajectory, --dataset
    with --trajectory (a TUM RGB-D folder, a COLMAP model, a transforms.json or an LLFF scene: images undistorted,
    camera and truth from the dataset), or --bag. A frame that cannot be read, or is not the camera's size, is
    "cannot verify", with its file named; the run goes on (in --realtime too).
    Poses are world_from_cam in the OpenCV camera frame (x right, y down, z forward), which is the ROS
    optical frame. Writes OUT/frames.jsonl, frames.csv, summary.json, timeline.png and report.md.
    Exit code 0 when no alert was raised and every frame with an estimate was verified or refused, 2 when an alert
    was raised, 3 when none was but the run went blind (frames that could not be verified: localisation unmonitored
    there, which is not "fine"), or, with --max-estimate-gap, the estimator was silent for longer than that.

    Args:
        out: Run folder to create (refused if it exists and is not empty, unless --overwrite).
        scene: A built-in run with exact truth: room-drift (100 frames, about a minute on 2 cores) or terrain-drift (80 frames); the harder profiles (verf.monitoring.drift.PROFILES) room-slow-drift (0.02 epsilon per frame, 60 frames), room-hover (0.8-1.2 epsilon, 50), room-intermittent (blurred, occluded and black frames, 50) and room-bad-map (a stretch where the map is poor, 50).
        images: A folder of images named by their time stamp in seconds (1305031102.175304.png), or with an rgb.txt of 'timestamp filename' lines.
        dataset: A posed dataset, read as `verf evaluate --dataset` reads it: a TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt, intrinsics.json with optional OpenCV distortion k1 k2 p1 p2 k3), a COLMAP model (sparse/0 with images/), a transforms.json or an LLFF scene. The images are undistorted onto the dataset's pinhole camera, which replaces --intrinsics (refused with --dataset); the dataset's poses are the truth unless --ground-truth is given. Frame times: a TUM folder's rgb.txt time stamps; a dataset without time stamps (COLMAP, transforms.json, LLFF) times frame i at i s in its image order (sorted by image name for COLMAP), so the trajectory's first column is then the frame index. The whole dataset is loaded into memory.
        trajectory: With --images or --dataset: the estimate, a TUM file of 'timestamp tx ty tz qx qy qz qw' lines (world_from_cam).
        bag: A ROS 1 .bag, a ROS 2 bag folder or an .mcap file with images, poses (PoseStamped, PoseWithCovarianceStamped or Odometry) and optionally CameraInfo.
        image_topic: With --bag: the sensor_msgs/Image or CompressedImage topic (found by type when there is one).
        pose_topic: With --bag: the estimate's topic (found by type when there is one).
        camera_info_topic: With --bag: the sensor_msgs/CameraInfo topic (found by type when there is one).
        intrinsics: A JSON file {fx, fy, cx, cy, width, height}, optionally with OpenCV distortion k1 k2 p1 p2 k3 (each frame is then undistorted onto the pinhole camera with the same K), or 'fx,fy,cx,cy,width,height'; required with --images, overrides the bag's CameraInfo; not taken with --dataset (its own camera is used).
        map: The scene map: a .npz mesh map (from `verf scene-export`), a .pt learned map (from `verf map-fit`), a 3D Gaussian Splatting .ply (INRIA format, from `verf map-fit` or your own training) or .splat, or builtin:NAME. Required with --images, --dataset and --bag.
        epsilon: Position tolerance in the map's units. Required with --images, --dataset and --bag.
        ground_truth: Optional TUM file of the true poses (same frame as the estimate), for scoring; with --dataset it replaces the dataset's poses as the truth.
        cam_from_body: Optional 4x4 (a file: JSON {"cam_from_body": [[...]]} or 16 numbers; or 16 numbers row-major) when the estimate and truth are body poses: world_from_cam = world_from_body @ inv(cam_from_body) (with --dataset: applied to the estimate and --ground-truth, not to the dataset's own camera poses).
        tolerance: Most seconds between an image and the pose paired with it; an image without one is reported as 'no-estimate'.
        methods: Monitors run on every frame.
        decide_by: Frame decision: safe (default: verf-fused's safe operating point, which accepts only when VERF-PnP verified and is confident the error is under epsilon, VERF-Light (if it could verify) agrees, and the fused probability clears its threshold; a call too close to make is a reject), any (reject if any verified monitor rejects), all (reject if all do), or one monitor. Cannot-verify when none verified.
        k: Raise the alert when k of the last n verified frames are rejected.
        n: The alert window, in verified frames.
        m: Clear the alert after m consecutive accepted frames.
        blind_after: Raise the blind state after this many consecutive cannot-verify frames.
        max_estimate_gap: Exit 3 (not fully monitored) when the estimator gave no pose for longer than this many seconds at a stretch (from the estimate before a gap of frames without one to the estimate after it), or gave none at all. Default: off; every gap is reported (summary.json estimate_gaps, report.md) but the estimator's own silence does not change the exit code, since a robot's localisation knows when it has no pose.
        flow: Dense optical flow backend of every monitor.
        workers: Parallel processes for the frames (0: every core); not with --realtime, which checks one frame at a time.
        realtime: Replay the run at its recorded rate through the real-time monitor: frames the checks cannot keep up with are skipped and reported.
        budget_ms: With --realtime: per-frame budget; a frame that waited longer than this for its check is skipped.
        max_queue: With --realtime: most frames waiting for a check (the oldest is dropped for a new one).
        speed: With --realtime: replay speed (2 plays the run twice as fast).
        frames: With --scene: number of frames (default 100 for room-drift, 80 for terrain-drift, 60 for room-slow-drift, 50 for the other profiles). With --dataset: monitor only its first N frames (default all).
        data: With --dataset: how it is read (a frame stride, TUM RGB-D pairing, another ground-truth trajectory or intrinsics file, COLMAP's images folder), as `verf evaluate --data.*` reads it.
        seed: With --scene: seed of the drift and the sensor noise.
        overwrite: Replace an existing run folder (only one that holds an earlier verf run).
        rerun: Also write a Rerun recording (.rrd, e.g. OUT/run.rrd) of the run: per frame the photo, the render at the estimate, the consistent matches and the verdict; over time the confidences, alerts and blind spans; in 3D the estimate, VERF-PnP's corrected pose and the truth beside the map as a point cloud. Open it with `rerun FILE.rrd`.
        rerun_connect: Also stream that recording live, frame by frame as each is decided, to a Rerun viewer that is already running: its port (9876 is where `rerun` on this machine listens), HOST:PORT, or rerun+http://HOST:PORT/proxy. From a robot: `rerun --serve-grpc` on it (or `rerun` on your laptop) and give that address; refused before the run when nothing listens there. The stream is sent from a process of its own: a viewer that is closed or stops answering during the run loses the live view (5 s after the run at most), not the run or the --rerun file. With --realtime the live view shows the photo, not the render at the estimate, which would take time from the checks; the --rerun file is written after the replay, with it.
    """
    from verf.cli import _check_run_size, _command_line
    from verf.monitoring.alerts import AlertConfig
    from verf.monitoring.frames import MonitoringConfig
    from verf.monitoring.runner import monitor_to_folder

    if dataset is not None:
        others = [f"--{o}" for o, v in (("scene", scene), ("images", images), ("bag", bag)) if v is not None]
        if others:
            raise InvalidInputError(f"--dataset cannot be combined with {' or '.join(others)}: give one source, "
                                    "--dataset with --trajectory (the images, camera and truth come from the dataset)")
        if intrinsics is not None:
            raise InvalidInputError("--dataset takes its camera from the dataset (intrinsics.json of a TUM folder, the "
                                    "COLMAP cameras) and undistorts the images onto it: drop --intrinsics")
    sources = [x for x in (scene, images, dataset, bag) if x is not None]
    if len(sources) != 1:
        raise InvalidInputError("give exactly one of --scene, --images (with --trajectory), --dataset (with "
                                "--trajectory) or --bag")
    if dataset is None and data != DatasetOptions():
        raise InvalidInputError("--data.* options say how --dataset is read; give --dataset, or drop them")
    if scene is not None:
        given = [f"--{o.replace('_', '-')}" for o, v in (
            ("map", map), ("epsilon", epsilon), ("trajectory", trajectory), ("intrinsics", intrinsics),
            ("ground_truth", ground_truth), ("cam_from_body", cam_from_body)) if v is not None]
        if given:
            raise InvalidInputError(f"--scene is a built-in run with its own map, epsilon, estimate and truth: drop "
                                    f"{', '.join(given)} (or give --images, --dataset or --bag instead of --scene)")
    source = next((name for name, v in (("scene", scene), ("images", images), ("dataset", dataset), ("bag", bag))
                   if v is not None), None)
    _refuse_unused(source, realtime, frames=frames, seed=seed, tolerance=tolerance, trajectory=trajectory,
                   image_topic=image_topic, pose_topic=pose_topic, camera_info_topic=camera_info_topic,
                   budget_ms=budget_ms, max_queue=max_queue, speed=speed, workers=workers)
    files = (images, dataset, trajectory, bag, ground_truth, *(p for p in (intrinsics, map, cam_from_body)
                                                               if p is not None and Path(p).exists()))
    for what, p in (("--trajectory", trajectory), ("--ground-truth", ground_truth), ("--map", map)):
        if p is not None and Path(p).is_dir():
            raise InvalidInputError(f"{what} {p} is a folder: give the file")
    check_run_folder(out, replace=overwrite, inputs=files, own=(rerun,))
    if rerun is not None:
        check_recording_path(rerun, inputs=files)
    if realtime and not (math.isfinite(budget_ms) and budget_ms > 0):
        raise InvalidInputError(f"--budget-ms must be a positive number of milliseconds, got {budget_ms}")
    if realtime and max_queue < 1:
        raise InvalidInputError(f"--max-queue must be at least 1 frame (the one waiting for its check), got {max_queue}")
    if not (math.isfinite(speed) and speed > 0):
        raise InvalidInputError(f"--speed must be a positive replay speed (1: as recorded), got {speed}")
    _check_run_size(None, workers)
    if max_estimate_gap is not None and not (math.isfinite(max_estimate_gap) and max_estimate_gap > 0):
        raise InvalidInputError(f"--max-estimate-gap must be a positive number of seconds, got {max_estimate_gap}")
    live = None
    if rerun is not None or rerun_connect is not None:
        from verf.monitoring.rerun_log import live_viewer, require_rerun

        require_rerun()  # before the run: rerun-sdk is an optional import
        live = None if rerun_connect is None else live_viewer(rerun_connect)
    config = MonitoringConfig(methods=tuple(methods), decide_by=decide_by,
                              alert=AlertConfig(k=k, n=n, m=m, blind_after=blind_after), flow=flow)
    body = _read_matrix(cam_from_body) if cam_from_body else None
    if scene is not None:
        from verf.monitoring.drift import make_drift_run

        print(f"building the built-in run {scene} ...", file=sys.stderr)
        run = make_drift_run(scene, seed=seed, n_frames=frames)
    else:
        from verf.cli import read_camera
        from verf.monitors.base import check_epsilon

        if map is None or epsilon is None:
            raise InvalidInputError("--images, --dataset and --bag need --map and --epsilon")
        _check_map_spec(map)  # before the run is read, which can take minutes; the workers load the map
        eps = check_epsilon(epsilon)
        intr, distortion = read_camera(intrinsics) if intrinsics else (None, None)
        if dataset is not None:
            from verf.monitoring.recorded import dataset_run

            if trajectory is None:
                raise InvalidInputError("--dataset needs --trajectory: the estimate, a TUM file ('timestamp tx ty tz "
                                        "qx qy qz qw'; the timestamp is the frame index for a dataset without time "
                                        "stamps)")
            from verf.cli import check_dataset_path

            check_dataset_path(dataset, data)  # the pool's processes share the frames (verf.datasets.shared_frames)
            print(f"reading the dataset {dataset} ...", file=sys.stderr)
            run = dataset_run(dataset, trajectory, eps, map, tolerance, ground_truth, body, frames, data)
        elif images is not None:
            from verf.monitoring.recorded import folder_run

            if trajectory is None or intr is None:
                raise InvalidInputError("--images needs --trajectory (a TUM file) and --intrinsics")
            run = folder_run(images, trajectory, intr, eps, map, tolerance, ground_truth, body, distortion)
        else:
            from verf.monitoring.recorded import bag_run

            run = bag_run(bag, intr, eps, map, tolerance, ground_truth, body, image_topic, pose_topic, camera_info_topic,
                          distortion)
    summary = monitor_to_folder(run, config, out, workers=workers, command=_command_line(), overwrite=overwrite,
                                realtime_budget_s=budget_ms / 1000.0 if realtime else None, max_queue=max_queue,
                                speed=speed, rerun=rerun, rerun_live=live)
    print(f"{summary['frames']} frames: {summary['frames_checked']} checked, {summary['frames_skipped']} skipped, "
          f"{summary['frames_without_estimate']} without an estimate")
    if summary["alert_spans"]:
        spans = ", ".join(f"{a['first_frame']}-{a['last_frame']}" for a in summary["alert_spans"])
        print(f"ALERT: the estimate left epsilon; alert spans (frames) {spans}; first at {summary['time_to_first_alert_s']:.2f} s")
    else:
        print("no alert")
    if summary["blind_spans"]:
        print("BLIND (cannot verify) spans (frames): " + ", ".join(f"{a['first_frame']}-{a['last_frame']}"
                                                              for a in summary["blind_spans"]))
    gaps = summary["estimate_gaps"]
    silent = max_estimate_gap is not None and (summary["longest_estimate_gap_s"] > max_estimate_gap
                                               or any(g["whole_run"] for g in gaps))
    if gaps:
        g = max(gaps, key=lambda x: x["silent_s"])
        print(("NO ESTIMATE" if silent else "no estimate") + f" in {len(gaps)} stretch{'es' if len(gaps) > 1 else ''} "
              f"of frames; the longest {g['silent_s']:.2f} s (frames {g['first_frame']}-{g['last_frame']})"
              + (f", over --max-estimate-gap {max_estimate_gap:g} s" if silent else ""))
    if summary.get("bar"):
        print("bar: " + ", ".join(f"{k_}={'yes' if v else 'NO'}" for k_, v in summary["bar"].items()))
    print(f"report: {out / 'report.md'}\ntimeline: {out / 'timeline.png'}")
    if rerun is not None:
        print(f"rerun recording: {rerun} (open it with `rerun {rerun}`)")
    if live is not None:
        print(f"rerun live view: streamed to {live}")
    if summary["alert_raised"]:
        return 2
    return 3 if summary["blind_spans"] or silent else 0


def _check_map_spec(spec: str) -> None:
    """Refuse a --map that names no map verf reads: a missing file, an unknown format, an unknown built-in scene."""
    if spec.startswith("builtin:"):
        from verf.scenes import SCENES

        name = spec.split(":", 1)[1]
        if name not in SCENES:
            raise InvalidInputError(f"--map {spec}: no built-in scene {name!r}; built-in maps: "
                                    + ", ".join(f"builtin:{n}" for n in SCENES))
        return
    from verf.maps import detect_map_format

    detect_map_format(spec)
