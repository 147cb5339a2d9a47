"""The ``verf`` command line: check, demo, evaluate, altitude, scene-export, map-fit, monitor.

Each command's options are the fields of the config dataclasses it runs (``EvaluateConfig``, ``MonitorSet``,
``LightConfig``, ``MPIFitConfig``, ...), so ``verf COMMAND --help`` lists every parameter with its docstring.
"""

import json
import os
import shlex
import signal
import sys
import warnings
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from verf.datasets.options import DatasetOptions
from verf.errors import InvalidInputError, VerfError
from verf.folders import check_output_file, check_run_folder
from verf.evaluation import EvaluateConfig
from verf.evaluation.runner import METHODS, MonitorSet
from verf.monitors import DisparityConfig, LightConfig, PnPMonitorConfig

CheckMethod = Literal["verf-fused-safe", "verf-light", "verf-pnp", "disparity", "verf-fused", "all"]


def check(
    image: Annotated[Path, tyro.conf.arg(metavar="IMAGE")],
    pose: Annotated[Path, tyro.conf.arg(metavar="POSE")],
    intrinsics: Annotated[str, tyro.conf.arg(metavar="INTRINSICS")],
    epsilon: Annotated[float, tyro.conf.arg(metavar="EPSILON")],
    map: Annotated[str, tyro.conf.arg(metavar="MAP")],
    /,
    method: CheckMethod = "verf-fused-safe",
    light: LightConfig = LightConfig(),
    pnp: PnPMonitorConfig = PnPMonitorConfig(),
    disparity: DisparityConfig = DisparityConfig(),
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    rerun: Path | None = None,
    rerun_connect: str | None = None,
) -> int:
    """Check one pose estimate: is the camera that took IMAGE within EPSILON of POSE?

    Exit code: 0 accepted, 2 rejected, 3 cannot verify (no verdict could be reached: a faulty photo, a map that
    cannot support one), 1 bad input. Every monitor parameter can be set (e.g. --light.sigma-px,
    --pnp.validate-correction); a monitor's flow backend is a subcommand, e.g.
    `light.flow.backend:raft --light.flow.backend.weights-path FILE`.

    Args:
        image: The sensor image (PNG/JPEG), taken at the unknown true pose.
        pose: The estimate, world_from_cam 4x4 in the OpenCV camera frame: a .json ({"world_from_cam": [[...]]}) or a text file of 16 numbers.
        intrinsics: A JSON file {fx, fy, cx, cy, width, height}, optionally with OpenCV distortion k1 k2 p1 p2 k3 (the photo is then undistorted onto the pinhole camera with the same K before the check), or "fx,fy,cx,cy,width,height" (pixels, OpenCV centres; no distortion).
        epsilon: Position tolerance, in the map's units.
        map: The scene map: a .npz mesh map (from `verf scene-export`), a .pt learned map (from `verf map-fit`), a 3D Gaussian Splatting .ply (INRIA format) or .splat, or builtin:NAME.
        method: Which monitor(s) decide: verf-fused-safe (the default) runs verf-light and verf-pnp and accepts only when verf-pnp verified and is confident the error is below epsilon, verf-light (if it could verify) agrees, and the fused probability clears its threshold (a call too close to make is a reject, and says so); verf-fused combines the two at the paper's 0.5 cut-off; all is verf-light, verf-pnp and disparity, each deciding.
        light: VERF-Light.
        pnp: VERF-PnP.
        disparity: Disparity Check.
        json_output: Print the verdicts as JSON instead of text.
        rerun: Also write a Rerun recording (.rrd) of the check: the photo, the render at the estimate, the consistent matches, the verdicts, and the estimate and VERF-PnP's corrected pose beside the map as a point cloud. Open it with `rerun FILE.rrd`.
        rerun_connect: Also send that recording to a Rerun viewer that is already running: its port (9876 is where `rerun` on this machine listens), HOST:PORT, or rerun+http://HOST:PORT/proxy; refused before the check when nothing listens there.
    """
    from verf.datasets.transforms_json import undistort
    from verf.io import load_map, read_image, read_pose
    from verf.monitors.base import strict_jsonable

    methods = {"all": METHODS, "verf-fused": ("verf-light", "verf-pnp", "verf-fused"),
               "verf-fused-safe": ("verf-light", "verf-pnp", "verf-fused-safe")}.get(method, (method,))
    live = None
    if rerun is not None or rerun_connect is not None:
        from verf.folders import check_recording_path
        from verf.monitoring.rerun_log import live_viewer, require_rerun

        if rerun is not None:
            check_recording_path(rerun)
        require_rerun()  # before the work: rerun-sdk is an optional import
        live = None if rerun_connect is None else live_viewer(rerun_connect)
    monitors = MonitorSet(light=light, pnp=pnp, disparity=disparity, methods=methods).build()
    if Path(map).is_dir():
        raise InvalidInputError(f"map {map} is a folder: give the map file (.npz, .pt, .ply or .splat) or builtin:NAME")
    for what, p in (("IMAGE", image), ("POSE", pose)):
        if Path(p).is_dir():
            raise InvalidInputError(f"{what} {p} is a folder: give the file")
    intr, distortion = read_camera(intrinsics)
    photo = read_image(image)
    if photo.shape[:2] != (intr.height, intr.width):  # said here in the command's terms, before undistortion
        h, w = photo.shape[:2]
        scale = f" (for a resized photo: fx and fy times {w / intr.width:.4g}, cx and cy to (c + 0.5) x " \
                f"{w / intr.width:.4g} - 0.5)" \
            if abs(w / intr.width * intr.height - h) <= 1 else ""  # one aspect ratio, to a pixel's rounding
        raise InvalidInputError(f"IMAGE {image} is {w}x{h} but INTRINSICS {intrinsics} are for {intr.width}x"
                                f"{intr.height}: give the camera's intrinsics at the photo's size{scale}")
    img = undistort(photo, intr, distortion)
    T = read_pose(str(pose))
    scene_map = load_map(map)
    by_method = monitors.verdicts(img, T, intr, epsilon, scene_map)
    verdicts = list(by_method.values())
    if json_output:
        print(json.dumps(strict_jsonable([v.to_dict() for v in verdicts]), indent=2))
    else:
        for v in verdicts:
            print(v.summary())
    deciding = verdicts[-1:] if method in ("verf-fused", "verf-fused-safe") else verdicts
    if rerun is not None or live is not None:
        from verf.monitoring.rerun_log import log_check

        observer = next((m for m in monitors.frame.values() if callable(getattr(m, "observe", None))), None)
        log_check(rerun, img, T, intr, epsilon, scene_map, by_method, observer, deciding, live=live)
        if rerun is not None:
            print(f"rerun recording: {rerun} (open it with `rerun {rerun}`)", file=sys.stderr)
        if live is not None:
            print(f"rerun live view: sent to {live}", file=sys.stderr)
    return check_exit_code(deciding)


def refuse_unused(options: dict) -> None:
    """Refuse options given a value other than their default that the chosen source or mode does not read, rather
    than ignore them. ``options``: {name: (value, default, whether it is read here, when it is read: "with ...")}."""
    unused: dict[str, list[str]] = {}  # when each is read: the options given
    for k, (value, default, read, when) in options.items():
        if value != default and not read:
            unused.setdefault(when, []).append(f"--{k.replace('_', '-')} {value}")
    if unused:
        said = [f"{' and '.join(given)} {'is' if len(given) == 1 else 'are'} only read {when}"
                for when, given in unused.items()]
        n = sum(len(g) for g in unused.values())
        raise InvalidInputError("; ".join(said) + f": drop {'it' if n == 1 else 'them'}")


def check_exit_code(deciding) -> int:
    """`verf check`'s exit code from the deciding verdicts: 0 every one accepts, 2 one that could verify rejects,
    3 none rejects but one could not verify (a script can tell a wrong pose from a frame verf cannot judge)."""
    if all(v.accepted for v in deciding):
        return 0
    return 2 if any(v.verified and not v.accepted for v in deciding) else 3


def evaluate(
    out: Annotated[Path, tyro.conf.arg(metavar="OUT")],
    /,
    scene: str = "room",
    dataset: Path | None = None,
    map: Path | None = None,
    sensor_views: Literal["train", "held-out"] = "held-out",
    epsilon: float = 0.05,
    max_side: int | None = None,
    data: DatasetOptions = DatasetOptions(),
    config: Annotated[EvaluateConfig, tyro.conf.arg(name="")] = EvaluateConfig(),
    overwrite: bool = False,
) -> int:
    """Run the evaluation protocol (docs/protocol.md) and write a run folder with the paper's table, metrics, figures and report.md.

    Every monitor parameter can be set (e.g. --light.sigma-px, --pnp.stereo.pnp.threshold-px); a monitor's flow
    backend is a subcommand, e.g. `light.flow.backend:raft --light.flow.backend.weights-path FILE` (then
    `pnp.flow.backend:...` and `disparity.flow.backend:...` for the others). `--executor ray` runs the tests on a
    Ray cluster (see --ray-address) with the same results as the local processes.

    Args:
        out: Run folder to create (refused if it exists and is not empty, unless --overwrite).
        scene: A built-in scene: room, room-far, terrain or tiny (not with --dataset, which replaces it).
        dataset: A photo dataset to evaluate instead of a built-in scene: an LLFF or NeX scene folder, a transforms.json, a COLMAP model (sparse/0 with images/), a TUM RGB-D folder or an INRIA cameras.json (the same readers as `verf map-fit`; lens distortion is removed).
        map: The learned map of the dataset (from `verf map-fit`); required with --dataset. With a built-in scene: a map file to check against instead of the scene's mesh map, `gaussians` for the scene's mesh converted to a Gaussian-splat map, or a bad map to test the map-reliability check on: `mesh-degraded` (vertices jittered by epsilon, texture blurred), `mesh-jitter` (by 0.3 epsilon), `mpi` (an MPI fitted to renders at every view), `mpi-arc` (an MPI fitted to one 45-degree arc, checked on it), `gaussians-jitter` (the Gaussian-splat conversion, every mean jittered by 0.3 epsilon), `gaussians-holes` (the conversion with 30 % of its 8-epsilon cells emptied: holes the background shows through).
        sensor_views: With --dataset: draw sensor images from the views the map was trained on (train) or from the held-out views (every 8th).
        epsilon: With --dataset: position tolerance in the dataset's units (0.05 is the paper's 5 cm in LLFF's NeRF units). Built-in scenes have their own (refused with them).
        max_side: With --dataset: shrink the photos (and their intrinsics) so that their long side is at most this many pixels before the tests run (e.g. 480 for a 1920x1080 capture: flow and renders cost about the pixel count). None: as loaded.
        data: With --dataset: how it is read (a frame stride, TUM RGB-D pairing, another trajectory or intrinsics file, COLMAP's images folder); give the same options `verf map-fit` had, so that the held-out views are the same frames.
        config: The tests, how they run, and the monitors.
        overwrite: Replace an existing run folder (only one that holds an earlier verf run).
    """
    from verf.evaluation import SceneSource, evaluate as run

    _check_run_size(config.n_tests, config.workers)
    config.monitors.build()  # fail early on a bad monitor set or flow backend
    check_run_folder(out, replace=overwrite)  # and on a run folder it cannot create or may not replace
    view_indices = None
    if dataset is None and data != DatasetOptions():
        raise VerfError("--data.* options say how --dataset is read; give --dataset, or drop them")
    own = "with --dataset (a built-in scene has its own views and epsilon)"
    refuse_unused({"scene": (scene, "room", dataset is None, "without --dataset, which is evaluated in place of a "
                                                             "built-in scene"),
                   "sensor_views": (sensor_views, "held-out", dataset is not None, own),
                   "epsilon": (epsilon, 0.05, dataset is not None, own),
                   "max_side": (max_side, None, dataset is not None, own)})
    if dataset is not None:
        from verf.datasets.evaluation import photo_source

        if map is None:
            raise VerfError("--dataset needs --map (a learned map made with `verf map-fit`)")
        check_dataset_path(dataset, data)  # the pool's processes share the photos (verf.datasets.shared_frames)
        source, view_indices = photo_source(dataset, map, sensor_views, epsilon, max_side, options=data)
    else:
        from verf.scenes import build_scene

        print(f"building scene {scene} ...", file=sys.stderr)
        built = build_scene(scene)
        scene_map = None
        from verf.evaluation.bad_maps import BAD_MAPS, bad_map

        if map is not None and str(map) in BAD_MAPS:
            print(f"making the bad map {map} of {built.name} (cached after the first time) ...", file=sys.stderr)
            built, scene_map = bad_map(built, str(map))
        elif map is not None and str(map) == "gaussians":
            from verf.maps.gaussians_from_mesh import cached_scene_splat_map

            print(f"converting the {built.name} mesh map to Gaussians (cached after the first time) ...", file=sys.stderr)
            scene_map = cached_scene_splat_map(built)
        elif map is not None:
            from verf.io import load_map

            scene_map = load_map(str(map))
        source = SceneSource(built, scene_map=scene_map)
    results = run(source, config, out, command=_command_line(), overwrite=overwrite, view_indices=view_indices)
    for variant, v in results["variants"].items():
        print(f"\n{source.name}, {variant} variant ({config.n_tests} tests):")
        print(v["table_text"])
    print(f"\nreport: {out / 'report.md'}\nfigures: {out / 'figures'}")
    return 0


def demo(out: Path = Path("runs/demo"), n_tests: int = 40, seed: int = 0, workers: int = 0) -> int:
    """The main job on a built-in default: build the room scene, run the protocol's tests with every monitor, print the table.

    Needs no data download and no GPU; under a minute on two cores. The full-size run is
    `verf evaluate runs/room --scene room --n-tests 1000` (about 25 minutes on two cores).

    Args:
        out: Run folder (replaced if it holds an earlier run; a folder with other files is refused).
        n_tests: Tests per variant (translation error only, and with up to 1 deg of rotation error too).
        seed: Seed of the tests and the sensor noise.
        workers: Parallel processes (0: every core).
    """
    import time

    from verf.evaluation import EvaluateConfig, SceneSource, evaluate as run
    from verf.scenes import build_scene

    t0 = time.time()
    _check_run_size(n_tests, workers)
    check_run_folder(out, replace=True)  # before the work: a demo replaces only an earlier run
    print("verf demo: building the built-in room scene (a textured mesh with exact ground truth) ...")
    source = SceneSource(build_scene("room"))
    res = run(source, EvaluateConfig(n_tests=n_tests, seed=seed, workers=workers), out, command=_command_line(),
              overwrite=True)
    for variant, what in (("translation", "translation error only"), ("rotation", "with up to 1 deg of rotation error too")):
        print(f"\nroom scene, epsilon {source.epsilon} m, {n_tests} tests, {what}:")
        print(res["variants"][variant]["table_text"])
    print(f"\nreport:  {out / 'report.md'}\nfigures: {out / 'figures'}")
    print(f"done in {time.time() - t0:.0f} s. {n_tests} tests per variant show the method; the full-size run "
          "(1000 tests per variant, about 25 minutes on two cores) is:\n"
          "  verf evaluate runs/room --scene room --n-tests 1000")
    return 0


def altitude(out: Path = Path("runs/altitude"), error_m: float = 15.0, seed: int = 0, workers: int = 0,
             overwrite: bool = False) -> int:
    """The paper's altitude experiment on the terrain scene: a fixed 15 m position error, epsilon 40 m, every view of the ascent.

    Args:
        out: Run folder.
        error_m: Fixed position error of every estimate, metres.
        seed: Seed of the error directions and sensor noise.
        workers: Parallel processes (0: every core).
        overwrite: Replace an existing run folder.
    """
    from verf.evaluation.altitude import altitude_experiment

    _check_run_size(None, workers)
    check_run_folder(out, replace=overwrite)
    altitude_experiment(out, error_m=error_m, seed=seed, workers=workers, command=_command_line(), overwrite=overwrite)
    print(f"figure: {out / 'altitude.png'}\nreport: {out / 'report.md'}")
    return 0


def scene_export(name: Annotated[str, tyro.conf.arg(metavar="NAME")], out: Annotated[Path, tyro.conf.arg(metavar="OUT")], /, n_images: int = 3, seed: int = 0,
                 format: Literal["check", "tum-rgbd", "colmap"] = "check", frames: int | None = None,
                 overwrite: bool = False) -> int:
    """Export a built-in scene: for `verf check` (its map (.npz), a few sensor images with their true poses, intrinsics, and a wrong pose), as a TUM RGB-D folder, or as a COLMAP model.

    Args:
        name: room, room-far, terrain or tiny.
        out: Folder to write.
        n_images: How many sensor images (format check).
        seed: Seed of the sensor noise and of the wrong pose.
        format: check (files for `verf check`); tum-rgbd (rgb/, depth/ with a Kinect-like depth model, rgb.txt, depth.txt, groundtruth.txt, intrinsics.json, map.npz); colmap (sparse/0 with a PINHOLE camera, exact poses and 3D points, images/, map.npz). Both are read back by `--dataset OUT`.
        frames: tum-rgbd and colmap: how many of the scene's views, in order (default: all).
        overwrite: Replace OUT when it holds an earlier export (its export.json, and nothing but the files an export writes); without it, OUT must be new or empty.
    """
    import shutil

    from verf.io import write_image
    from verf.maps.mesh import save_mesh
    from verf.scenes import build_scene

    if format == "check" and frames is not None:
        raise InvalidInputError("--frames is for --format tum-rgbd or colmap; the check format takes --n-images")
    if format == "check" and not 1 <= n_images <= MAX_CHECK_IMAGES:
        raise InvalidInputError(f"--n-images must be 1 to {MAX_CHECK_IMAGES}, got {n_images} (a whole run of frames is "
                                "--format tum-rgbd or colmap)")
    if frames is not None and frames < 1:
        raise InvalidInputError(f"--frames must be at least 1, got {frames}")
    scene = build_scene(name)
    if frames is not None and frames > len(scene.views):
        raise InvalidInputError(f"--frames {frames}: the {name} scene has {len(scene.views)} views")
    if _check_export_folder(out, overwrite):
        shutil.rmtree(out)
    if format != "check":
        from verf.scenes.export import export_colmap, export_tum_rgbd

        if format == "tum-rgbd":
            export_tum_rgbd(scene, out, n_frames=frames, seed=seed)
            what = "rgb/, depth/, rgb.txt, depth.txt, groundtruth.txt, intrinsics.json"
        else:
            export_colmap(scene, out, n_images=frames, seed=seed)
            what = "sparse/0 (COLMAP model), images/"
        print(f"wrote {out}: {what}, map.npz, export.json (epsilon {scene.epsilon} {scene.units})")
        print(f"try: verf evaluate runs/{scene.name}-{format} --dataset {out} --map {out}/map.npz --epsilon {scene.epsilon}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    save_mesh(scene.map.mesh, out / "map.npz")
    (out / "intrinsics.json").write_text(json.dumps(scene.intrinsics.to_dict(), indent=2))
    rng = np.random.default_rng(seed)
    views = np.linspace(0, len(scene.views) - 1, n_images).astype(int)
    for k, v in enumerate(views):
        T = scene.views[v]
        write_image(out / f"sensor_{k}.png", scene.sensor_image(T, rng))
        (out / f"pose_true_{k}.json").write_text(json.dumps({"world_from_cam": T.tolist()}, indent=2))
        for label, scale in (("near", 0.4), ("far", 3.0)):
            d = rng.normal(size=3)
            Te = T.copy()
            Te[:3, 3] += scale * scene.epsilon * d / np.linalg.norm(d)
            (out / f"pose_{label}_{k}.json").write_text(json.dumps({"world_from_cam": Te.tolist()}, indent=2))
    (out / "export.json").write_text(json.dumps({"scene": scene.name, "format": "check", "images": int(n_images),
                                                 "seed": seed, "epsilon": scene.epsilon, "units": scene.units}))
    print(f"wrote {out}: map.npz, intrinsics.json, sensor_K.png, pose_true/near/far_K.json (epsilon {scene.epsilon} {scene.units})")
    print(f"try: verf check {out}/sensor_0.png {out}/pose_near_0.json {out}/intrinsics.json {scene.epsilon} {out}/map.npz")
    return 0


def _map_fit_command():
    """`verf map-fit`, built only when it runs: its config lives beside the fitting code, which imports torch."""
    from verf.maps.gaussian_fit import GaussianFitConfig
    from verf.maps.mpi_fit import MPIFitConfig
    from verf.maps.rgbd_fusion import RGBDFusionConfig

    def map_fit(
        dataset: Annotated[Path, tyro.conf.arg(metavar="DATASET")],
        out: Annotated[Path, tyro.conf.arg(metavar="OUT")],
        /,
        fit: Annotated[MPIFitConfig, tyro.conf.arg(name="")] = MPIFitConfig(),
        representation: Literal["auto", "mpi", "gaussians", "rgbd-fusion"] = "auto",
        gaussians: GaussianFitConfig = GaussianFitConfig(),
        rgbd: RGBDFusionConfig = RGBDFusionConfig(),
        held_out: bool = True,
        resume: bool = False,
        overwrite: bool = False,
        data: DatasetOptions = DatasetOptions(),
    ) -> int:
        import dataclasses
        import math
        import time

        from verf.datasets.evaluation import record_fitted_names
        from verf.datasets.options import read_dataset
        from verf.maps.gaussian_fit import choose_representation, fit_gaussians
        from verf.maps.mpi_fit import fit_mpi

        t_start = time.perf_counter()
        _check_fit_budget(fit.minutes, fit.steps)
        _check_device(fit.device)
        check_output_file(out)  # before the fit: a fit that cannot be written is minutes lost
        if out.exists() and not (resume or overwrite):
            raise InvalidInputError(f"{out} exists: pass --resume to continue its fit, or --overwrite to replace it "
                                    "with a new one (or give another path)")
        if resume and overwrite:
            raise InvalidInputError("--resume continues the map at OUT and --overwrite replaces it: give one")
        if resume and not out.exists():
            raise InvalidInputError(f"--resume: there is no map at {out} to continue; drop --resume for a new fit")
        if held_out:  # the closing map-check writes its report into a folder beside the map, named after it
            _check_report_folder(out.with_suffix(""), "the closing map-check's folder")
        if representation != "auto":
            _check_map_suffix(out, representation)  # before the dataset is read, which can take minutes
        check_dataset_path(dataset, data)
        ds = read_dataset(dataset, data)
        train = ds.train_indices() if held_out else list(range(len(ds.world_from_cam)))
        if resume:
            _check_resumed_views(out, [ds.image_names[int(i)] for i in train], fit)
        if representation == "auto":
            representation, why = ("rgbd-fusion", "the dataset has depth images") if ds.depths is not None \
                else choose_representation(ds, train)
            print(f"representation: {representation} ({why})", file=sys.stderr)
            _check_map_suffix(out, representation, why)
        if representation == "rgbd-fusion":
            from verf.maps.rgbd_fusion import fuse_rgbd

            if fit.steps is not None and rgbd.refine_steps is None:
                rgbd = dataclasses.replace(rgbd, refine_steps=fit.steps)
            total = min(rgbd.map_fit_minutes, fit.minutes or math.inf) - (time.perf_counter() - t_start) / 60.0
            fuse_rgbd(ds, rgbd, out, train_indices=train, total_minutes=total)
        elif representation == "gaussians":
            fit_gaussians(ds, dataclasses.replace(gaussians, minutes=fit.minutes, steps=fit.steps), out,
                          train_indices=train, progress=True, resume=resume)
        else:
            fit_mpi(ds, fit, out, train_indices=train, progress=True, resume=resume)
        if representation != "mpi":  # the .ply's MAP.fit.json: the frames by name, whatever --data.stride numbers them
            record_fitted_names(out, [ds.image_names[int(i)] for i in train])
        print(f"map written to {out}")
        if held_out:
            print(f"checking the map on the held-out views (verf map-check --max-side {FIT_CHECK_MAX_SIDE} "
                  f"--max-views {FIT_CHECK_MAX_VIEWS}) ...", file=sys.stderr)
            del ds  # the check reads the dataset again; its path, camera and size were checked before the fit
            return _closing_map_check(out, dataset, data)
        return 0

    map_fit.__doc__ = _MAP_FIT_DOC
    return map_fit


_MAP_FIT_DOC = """Fit a learned map (a multiplane image, or 3D Gaussians) to posed photos and save it as one file.

    It closes with `verf map-check` on the held-out views, and exits as that does: 0 the map supports verification
    there, 3 the map was written but does not (the check's sentence says why); 1 bad input, nothing written.

    Args:
        dataset: An LLFF scene folder, a NeX scene folder, a COLMAP model, a TUM RGB-D folder, or a transforms.json (or its folder).
        out: The map file to write: .pt for an MPI, .ply for Gaussians (another ending is refused before the fit); written atomically, so an interrupt leaves the last checkpoint.
        fit: How the MPI is built and fitted; --minutes and --steps are the budget of any representation (rgbd-fusion: --minutes and --rgbd.map-fit-minutes, default 10, the smaller, bound the whole run, loading, fusion, refinement and the closing map-check, and --steps the refinement's steps).
        representation: mpi (forward-facing captures), gaussians (an INRIA 3DGS .ply, fitted on the CPU), rgbd-fusion (an INRIA 3DGS .ply fused from an RGB-D run's depth and poses, colours fitted to the photos, then refined against them; minutes on the CPU), or auto: rgbd-fusion when the dataset has depth images, else chosen from the capture's geometry (MPI when the cameras' optical axes lie within 30 deg of their mean and the dataset has near/far bounds), saying which and why.
        gaussians: How the 3D Gaussians are initialised and fitted (with --representation gaussians).
        rgbd: How depth is fused into Gaussians (with --representation rgbd-fusion), then refined against the training photos for --rgbd.refine-minutes (default 3, less where --rgbd.map-fit-minutes or --minutes leave less; 0: the fused map as it is).
        held_out: Keep every 8th view out of training (the protocol's held-out sensor views).
        resume: Continue from an existing file at OUT (fitted on the same views; refused otherwise).
        overwrite: Replace an existing file at OUT with a new fit (without it, or --resume, an existing OUT is refused).
        data: How the dataset is read: a frame stride (a long RGB-D run need not be loaded whole), TUM RGB-D pairing, another trajectory or intrinsics file, COLMAP's images folder. The map records the names of the frames it was fitted on, so `verf evaluate` refuses held-out views it saw whatever options it reads them with.
    """


FIT_CHECK_MAX_SIDE = 640
"""The photos' long side (pixels) in the check `verf map-fit` closes with: a phone capture at full size takes
minutes per view there (the fox at 1080x1920: over 4 minutes for 7 views)."""
FIT_CHECK_MAX_VIEWS = 24
"""The held-out views (evenly spread) whose surroundings that check probes, five VERF-PnP checks each: a 700-frame
RGB-D run holds 88 held-out frames, whose 440 checks alone would take several minutes on 2 cores."""


def map_check(
    map: Annotated[str, tyro.conf.arg(metavar="MAP")],
    dataset: Annotated[Path, tyro.conf.arg(metavar="DATASET")],
    /,
    out: Path | None = None,
    epsilon: float = 0.05,
    max_side: int | None = None,
    max_views: int | None = None,
    data: DatasetOptions = DatasetOptions(),
) -> int:
    """Can MAP support verification on DATASET's views, and how far from them? Held-out PSNR and SSIM per view, the
    map-reliability signals at the views and 1 and 2 epsilon away, the capture's geometry, and one sentence.

    Exit code: 0 the map supports verification at these views, 3 it does not (its sentence says why: too few checks
    pass the map-reliability gate there, or an MPI of a capture that is not forward-facing), 1 bad input.

    Args:
        map: The map to check (.pt from `verf map-fit`, a 3DGS .ply or .splat, a .npz mesh map).
        dataset: The posed photos it was made from (the same folder or file `verf map-fit` took).
        out: Folder for map_check.json and map_check.png (default: beside the map, named after it).
        epsilon: The position tolerance the map should support, in the dataset's units (0.05 in LLFF's NeRF units).
        max_side: Shrink the photos (and their intrinsics) so that their long side is at most this many pixels before checking, as `verf evaluate --max-side` does. None: as loaded.
        max_views: Probe the map-reliability signals around at most this many of the views (evenly spread; five checks each), for a long run; PSNR and SSIM are still measured at every view. None: all of them.
        data: How the dataset is read (as `verf map-fit --data.*` read it).
    """
    from verf.evaluation.map_check import check_map
    from verf.maps import MAP_FORMATS

    map_suffixes = {sfx for f in MAP_FORMATS for sfx in f.suffixes}
    if Path(map).is_dir() and Path(dataset).suffix.lower() in map_suffixes and Path(dataset).is_file():
        raise InvalidInputError(f"{map} is a folder and {dataset} a map file: the map comes first, "
                                f"`verf map-check {dataset} {map}`")
    from verf.monitors.base import check_epsilon

    check_epsilon(epsilon)  # before the work: the poses 1 and 2 epsilon from each view need a finite distance
    _check_report_folder(Path(out) if out is not None else Path(map).with_suffix(""), "map-check's report folder")
    check_dataset_path(dataset, data)
    return _report_map_check(check_map(map, dataset, out, epsilon, max_side=max_side, max_views=max_views,
                                       options=data))


def _closing_map_check(map_path: Path, dataset: Path, data: DatasetOptions) -> int:
    """`verf map-check` as `verf map-fit` closes, on the photos shrunk and the probes capped (FIT_CHECK_*); its exit
    code."""
    from verf.evaluation.map_check import check_map

    return _report_map_check(check_map(map_path, dataset, None, max_side=FIT_CHECK_MAX_SIDE,
                                       max_views=FIT_CHECK_MAX_VIEWS, options=data))


def _report_map_check(result: dict) -> int:
    """Print a map check's result (per view, per distance, its sentence); its exit code."""
    for q in result["per_view"]:
        print(f"view {q['view']}: PSNR {q['psnr']:.2f} dB, SSIM {q['ssim']:.3f}")
    for d, f in result["reliability_pass_fraction"].items():
        print(f"{d} epsilon from the views: {100 * f:.0f} % of checks pass the map-reliability gate")
    print(result["sentence"])
    return 0 if result["supports_verification"] else 3  # as `verf check`: 3 is "cannot verify"


def _map_fit_listing(dataset: Annotated[Path, tyro.conf.arg(metavar="DATASET")],
                     out: Annotated[Path, tyro.conf.arg(metavar="OUT")], /) -> int:
    raise AssertionError("main() builds the real command when map-fit runs")


_map_fit_listing.__doc__ = _MAP_FIT_DOC


def _command_line() -> str:
    return "verf " + " ".join(shlex.quote(a) for a in sys.argv[1:])


_PACKAGE = Path(__file__).resolve().parent
_PYTHON_FORMAT = warnings.formatwarning


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """verf's own warnings as one plain line a user can read (the frames a TUM reader dropped, say); other
    libraries' as Python writes them."""
    if _PACKAGE in Path(filename).resolve().parents:
        return f"verf: warning: {message}\n"
    return _PYTHON_FORMAT(message, category, filename, lineno, line)


EXPORT_FILES = ("map.npz", "intrinsics.json", "export.json", "sensor_*.png", "pose_*.json", "rgb", "depth", "rgb.txt",
                "depth.txt", "groundtruth.txt", "sparse", "images")
"""Everything `verf scene-export` writes at its folder's top, in any format."""


MAX_CHECK_IMAGES = 100
"""The most sensor images `verf scene-export` writes in its check format (each with three poses)."""


def _is_export(folder: Path) -> bool:
    """Whether ``folder`` is one that `verf scene-export` wrote: its export.json, which every format writes, names
    the scene and the format."""
    try:
        meta = json.loads((folder / "export.json").read_text())
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(meta, dict) and {"scene", "format"} <= meta.keys() and (folder / "map.npz").is_file()


def _check_export_folder(out: Path, overwrite: bool) -> bool:
    """Whether OUT holds an earlier export that --overwrite replaces; InvalidInputError when OUT is a file, lies under
    one, or holds anything else (an export into it would mix or replace files)."""
    from verf.folders import check_folder_path

    check_folder_path(out, str(out), "give the folder to write the export into")
    if not out.is_dir() or not any(out.iterdir()):
        return False
    foreign = sorted(p.name for p in out.iterdir() if not any(p.match(pat) for pat in EXPORT_FILES))
    if foreign or not _is_export(out):
        raise InvalidInputError(f"{out} is not empty and not an earlier export "
                                f"({', '.join(foreign[:5]) or 'no export.json of verf scene-export'}): give a new or "
                                "empty folder")
    if not overwrite:
        raise InvalidInputError(f"{out} holds an earlier export: pass --overwrite to replace it, or give a new folder")
    return True


def read_camera(spec: str):
    """(pinhole Intrinsics, OpenCV distortion (5,): k1 k2 p1 p2 k3) of a command's INTRINSICS: a JSON file, whose
    distortion keys (as in a TUM RGB-D folder's intrinsics.json) are read, not ignored, or the six numbers
    'fx,fy,cx,cy,width,height', which have none."""
    import numpy as np

    from verf.datasets.tum_rgbd import read_intrinsics as read_camera_file
    from verf.io import read_intrinsics

    intr = read_intrinsics(spec)  # the pinhole, and a file that is not a JSON object of it, refused as before
    if not Path(spec).is_file():
        return intr, np.zeros(5)
    _, distortion, _depth_scale = read_camera_file(Path(spec))  # refuses skew and other lens models
    return intr, distortion


def _map_suffixes() -> dict[str, tuple[str, ...]]:
    """The file name endings of what each representation writes, as verf.maps.MAP_FORMATS reads them: an MPI is a
    torch file, Gaussians an INRIA 3DGS .ply (which splat viewers and GPU tools open by its name)."""
    from verf.maps import MAP_FORMATS

    by_name = {f.name: f.suffixes for f in MAP_FORMATS}
    return {"mpi": by_name["mpi"], "gaussians": by_name["gaussians-ply"], "rgbd-fusion": by_name["gaussians-ply"]}


def _check_map_suffix(out: Path, representation: str, why: str | None = None) -> None:
    """Refuse a map path whose ending says another format: an MPI written as map.ply is not a PLY to any other tool."""
    map_suffixes = _map_suffixes()
    suffixes = map_suffixes[representation]
    if out.suffix.lower() in suffixes:
        return
    chosen = f"auto chose {representation} ({why})" if why else f"--representation {representation}"
    other = ("; for Gaussians in a .ply, give --representation gaussians" if representation == "mpi"
             else "; for an MPI, give --representation mpi and a .pt path" if out.suffix.lower() in map_suffixes["mpi"]
             else "")
    raise InvalidInputError(f"{out}: {chosen} writes a {' or '.join(suffixes)} file; name OUT "
                            f"{out.with_suffix(suffixes[0]).name}{other}")


def check_dataset_path(path: Path, options: DatasetOptions | None = None) -> None:
    """A dataset is a folder (LLFF, NeX, COLMAP model, TUM RGB-D) or a transforms.json: any other file is refused by
    name here, where the readers would say only that no dataset exists at the path. A TUM RGB-D folder without its
    camera (a sequence as the benchmark publishes it) is refused with the file to write, before the frames load; so is
    a camera file with skew or another lens model (as ``--intrinsics`` is), and a run too long for the free memory
    (``verf.datasets.tum_rgbd.check_folder``, which its reader runs too)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() != ".json":
        raise InvalidInputError(f"dataset {path} is a file: give the dataset's folder (an LLFF or NeX scene, a COLMAP "
                                "model, a TUM RGB-D folder) or its transforms.json")
    from verf.datasets.tum_rgbd import check_folder, is_tum_rgbd_dir

    if is_tum_rgbd_dir(path):
        options = options or DatasetOptions()
        check_folder(path, options.intrinsics, options.stride)


MAP_CHECK_FILES = ("map_check.json", "map_check.png")
"""What `verf map-check` writes into its report folder, which it may rewrite."""


def _check_report_folder(folder: Path, what: str) -> None:
    """A folder a command will write its report into: InvalidInputError when it is a file or lies under one."""
    from verf.folders import check_folder_path

    check_folder_path(folder, f"{folder} ({what})", "move it, or give another path")
    other = sorted(p.name for p in folder.iterdir() if p.name not in MAP_CHECK_FILES) if folder.is_dir() else []
    if other:
        raise InvalidInputError(f"{folder} ({what}) holds {', '.join(other[:3])}{' ...' if len(other) > 3 else ''}, "
                                "which map-check did not write: give map-check another --out (map-fit: another OUT)")


def _check_device(device: str | None) -> None:
    """--device: a torch device this machine has (None: CUDA when there is one, else the CPU)."""
    if device is None:
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise InvalidInputError(f"--device {device!r} is not a torch device: give cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InvalidInputError(f"--device {device}: this torch has no CUDA device (a CPU build, or no GPU); give "
                                "--device cpu, or leave it out")
    if dev.type not in ("cpu", "cuda"):
        raise InvalidInputError(f"--device {device}: verf fits on cpu or cuda")


def _check_resumed_views(out: Path, names: list[str], fit) -> None:
    """--resume: the map at OUT must have been fitted on the training views of this dataset (by name, where it records
    them), or the held-out record and the fit's own data no longer match; an MPI keeps its planes and colour groups,
    so options that ask for others are refused."""
    from verf.datasets.evaluation import fitted_views
    from verf.io import load_map

    scene_map = load_map(str(out))
    for option, have in (("planes", getattr(scene_map, "planes", None)),
                         ("color_groups", getattr(scene_map, "color_groups", None))):
        want = getattr(fit, option, None)
        if have is not None and want is not None and int(have) != int(want) and type(scene_map).__name__ == "MPIMap":
            raise InvalidInputError(f"--resume: {out} has {have} {option.replace('_', ' ')} and --{option.replace('_', '-')} "
                                    f"asks for {want}; a resumed fit keeps its own (drop the option, or --overwrite)")
    _, fitted = fitted_views(scene_map, out)
    if fitted is not None and set(fitted) != set(names):
        missing = sorted(set(names) - set(fitted))
        raise InvalidInputError(f"--resume: {out} was fitted on other views than this dataset's training views "
                                f"({len(set(fitted) & set(names))} of {len(names)} shared"
                                + (f"; e.g. {missing[0]} is new" if missing else "") +
                                "): resume it on the dataset it was fitted on, or --overwrite it")


MAX_TESTS = 100_000
"""Most --n-tests per variant: 1,000 is the protocol's full run (about 25 minutes on two cores on the room), so
more than this is a typo, whose tests would fill memory before the first one ran."""


def _check_run_size(n_tests: int | None, workers: int) -> None:
    """--n-tests and --workers, refused before the scene is built when they cannot run."""
    if n_tests is not None and not 1 <= n_tests <= MAX_TESTS:
        raise InvalidInputError(f"--n-tests must be 1 to {MAX_TESTS:,} tests per variant (1,000 is the protocol's full "
                                f"run), got {n_tests}")
    if workers < 0:
        raise InvalidInputError(f"--workers must be 0 (every core) or a number of processes, got {workers}")


def _check_fit_budget(minutes: float | None, steps: int | None) -> None:
    """--minutes and --steps bound a fit; a budget that never ends or ends before it starts is refused."""
    import math

    if minutes is not None and not (math.isfinite(minutes) and minutes > 0):
        raise InvalidInputError(f"--minutes must be a positive, finite number of minutes, got {minutes}")
    if steps is not None and steps < 1:
        raise InvalidInputError(f"--steps must be at least 1, got {steps}")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so that it ends as Ctrl-C does: its temporary run folder removed, its
    worker processes stopped, one line said (a supervisor's stop, `timeout`, `kill`)."""


_STOP_SIGNALS: list[int] = []
"""The stop signals received during this command (SIGINT, SIGTERM): a fit that catches the interrupt to save its
state raises a KeyboardInterrupt of its own, which is still a termination when SIGTERM caused it."""


def _stop(signum, frame):
    """The first Ctrl-C or SIGTERM: raised as KeyboardInterrupt (Terminated) where the command is; the ones after it
    are ignored, so that a second Ctrl-C cannot cut the cleanup short or end the process on a traceback (SIGKILL
    still ends it)."""
    _STOP_SIGNALS.append(signum)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import threading

    defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    previous = {}  # only where Python's defaults stand (not in a thread, nor where the caller set its own handlers)
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, _stop) for sig, default in defaults.items()
                    if signal.getsignal(sig) == default}
    _STOP_SIGNALS.clear()
    try:
        return _main(argv)
    finally:  # after a stop signal the process is ending: later ones stay ignored while the interpreter exits
        if not _STOP_SIGNALS:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def _main(argv: list[str] | None) -> int:
    warnings.formatwarning = _format_warning
    args = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in args if not a.startswith("-")), None)
    commands = {
        "check": check,
        "demo": demo,
        "evaluate": evaluate,
        "altitude": altitude,
        "scene-export": scene_export,
        "map-fit": _map_fit_command() if chosen == "map-fit" else _map_fit_listing,
        "map-check": map_check,
        "monitor": __import__("verf.monitoring.cli", fromlist=["monitor"]).monitor,
    }
    try:
        rc = tyro.extras.subcommand_cli_from_dict(commands, args=args, prog="verf",
                                                  description="verf: run-time verification of camera pose estimates.")
        sys.stdout.flush()  # here, not at exit, so that a reader that went away is caught below
    except VerfError as e:
        print(f"verf: error: {e}", file=sys.stderr)
        return 1
    except SystemExit as e:
        if e.code == 2:  # a usage error (tyro): 1 like every other error, so that 2 stays "rejected" / "alert"
            return 1
        raise
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (Terminated); a fit's says where it saved its state
        terminated = isinstance(e, Terminated) or signal.SIGTERM in _STOP_SIGNALS
        print(f"verf: {'terminated' if terminated else 'interrupted'}" + (f": {e}" if str(e) else ""), file=sys.stderr)
        return 143 if terminated else 130
    except BrokenPipeError:  # the reader of stdout went away (`verf check ... --json | head`): no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:  # what the system refused (a folder it will not create, a name too long, a full disk):
        name = str(e.filename) if e.filename else ""  # one line, as for any other bad input
        where = f" ({name if len(name) <= 120 else name[:60] + '...' + name[-40:]})" if name else ""
        print(f"verf: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
