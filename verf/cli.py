"""The ``verf`` command line: check, demo, evaluate, altitude, scene export, map fit."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from verf.errors import VerfError

Method = Literal["verf-light", "verf-pnp", "disparity", "all"]
FlowName = Literal["dis", "dis-fast", "dis-ultrafast", "farneback", "raft", "raft-small"]


def _flow_config(flow, raft_weights):  # interim, replaced by config subcommands
    from verf.flow import RaftConfig, flow_preset

    if flow.startswith("raft"):
        return RaftConfig(weights_path=raft_weights, variant="small" if flow == "raft-small" else "large")
    return flow_preset(flow)


def _monitors(method: Method, flow: FlowName, raft_weights: str | None, validate_correction: bool = False):
    from verf.monitors import (
        DisparityCheck, DisparityConfig, FlowSettings, LightConfig, PnPMonitorConfig, VerfLight, VerfPnP,
    )

    fs = FlowSettings(backend=_flow_config(flow, raft_weights))
    backend = fs.setup()
    out = []
    if method in ("verf-light", "all"):
        out.append(VerfLight(LightConfig(flow=fs), flow=backend))
    if method in ("verf-pnp", "all"):
        out.append(VerfPnP(PnPMonitorConfig(flow=fs, validate_correction=validate_correction), flow=backend))
    if method in ("disparity", "all"):
        out.append(DisparityCheck(DisparityConfig(flow=fs), flow=backend))
    return out


def check(
    image: Annotated[Path, tyro.conf.arg(metavar="IMAGE")],
    pose: Annotated[Path, tyro.conf.arg(metavar="POSE")],
    intrinsics: Annotated[str, tyro.conf.arg(metavar="INTRINSICS")],
    epsilon: Annotated[float, tyro.conf.arg(metavar="EPSILON")],
    map: Annotated[str, tyro.conf.arg(metavar="MAP")],
    /,
    method: Method = "all",
    flow: FlowName = "dis",
    raft_weights: str | None = None,
    validate_correction: bool = False,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> int:
    """Check one pose estimate: is the camera that took IMAGE within EPSILON of POSE?

    Args:
        image: The sensor image (PNG/JPEG), taken at the unknown true pose.
        pose: The estimate, world_from_cam 4x4 in the OpenCV camera frame: a .json ({"world_from_cam": [[...]]}) or a text file of 16 numbers.
        intrinsics: A JSON file {fx, fy, cx, cy, width, height} or "fx,fy,cx,cy,width,height" (pixels, OpenCV centres).
        epsilon: Position tolerance, in the map's units.
        map: The scene map: a .npz mesh map (from `verf scene export`), a .pt learned map (from `verf map fit`), a 3D Gaussian Splatting .ply (INRIA format) or .splat, or builtin:NAME.
        method: Which monitor(s) to run.
        flow: Dense optical flow backend.
        raft_weights: Local torchvision RAFT weights file, for --flow raft.
        validate_correction: VERF-PnP: accept its corrected pose only if VERF-Light finds it within epsilon.
        json_output: Print the verdicts as JSON instead of text.
    """
    from verf.io import load_map, read_image, read_intrinsics, read_pose

    intr = read_intrinsics(intrinsics)
    img = read_image(image)
    T = read_pose(str(pose))
    scene_map = load_map(map)
    verdicts = [m.check(img, T, intr, epsilon, scene_map) for m in _monitors(method, flow, raft_weights, validate_correction)]
    if json_output:
        from verf.evaluation.report import _jsonable

        print(json.dumps(_jsonable([v.to_dict() for v in verdicts]), indent=2))
    else:
        for v in verdicts:
            print(v.summary())
    return 0 if all(v.accepted for v in verdicts) else 2


def evaluate(
    out: Annotated[Path, tyro.conf.arg(metavar="OUT")],
    /,
    scene: str | None = "room",
    dataset: Path | None = None,
    map: Path | None = None,
    sensor_views: Literal["train", "held-out"] = "held-out",
    epsilon: float = 0.05,
    n_tests: int = 1000,
    seed: int = 0,
    variants: tuple[Literal["translation", "rotation"], ...] = ("translation", "rotation"),
    methods: tuple[Literal["disparity", "verf-pnp", "verf-light", "verf-light-paper", "verf-light-true-e", "verf-fused"], ...] = ("disparity", "verf-pnp", "verf-light", "verf-fused"),
    workers: int = 0,
    flow: FlowName = "dis",
    raft_weights: str | None = None,
    overwrite: bool = False,
) -> int:
    """Run the evaluation protocol (docs/protocol.md) and write a run folder with the paper's table, metrics, figures and report.md.

    Args:
        out: Run folder to create (refused if it exists and is not empty, unless --overwrite).
        scene: A built-in scene: room, room-far, terrain or tiny. Ignored when --dataset is given.
        dataset: A photo dataset (LLFF scene folder, NeX scene folder or transforms.json) to evaluate instead of a built-in scene.
        map: The learned map of the dataset (from `verf map fit`); required with --dataset. With a built-in scene: a map file to check against instead of the scene's mesh map, or `gaussians` for the scene's mesh converted to a Gaussian-splat map.
        sensor_views: With --dataset: draw sensor images from the views the map was trained on (train) or from the held-out views (every 8th).
        epsilon: With --dataset: position tolerance in the dataset's units (0.05 is the paper's 5 cm in LLFF's NeRF units). Built-in scenes use their own.
        n_tests: Tests per variant.
        seed: Seed of the test generator and sensor noise.
        variants: translation (the paper's), rotation (adds up to 1 deg of rotation error), or both.
        methods: Monitors to run: verf-light-paper is VERF-Light without rotation compensation (the paper's), verf-light-true-e is given the true essential matrix (a study, not a monitor), verf-fused combines verf-light and verf-pnp.
        workers: Parallel processes (0: every core).
        flow: Dense optical flow backend for every monitor.
        raft_weights: Local torchvision RAFT weights file, for --flow raft.
        overwrite: Replace an existing run folder.
    """
    from verf.evaluation import EvaluateConfig, MonitorSet, SceneSource, evaluate as run
    from verf.monitors import DisparityConfig, FlowSettings, LightConfig, PnPMonitorConfig

    fs = FlowSettings(backend=_flow_config(flow, raft_weights))
    fs.setup()  # fail early on a bad backend
    monitors = MonitorSet(LightConfig(flow=fs), PnPMonitorConfig(flow=fs), DisparityConfig(flow=fs), tuple(methods))
    cfg = EvaluateConfig(n_tests=n_tests, seed=seed, variants=tuple(variants), workers=workers, monitors=monitors)
    view_indices = None
    if dataset is not None:
        from verf.datasets.evaluation import photo_source

        if map is None:
            raise VerfError("--dataset needs --map (a learned map made with `verf map fit`)")
        source, view_indices = photo_source(dataset, map, sensor_views, epsilon)
    else:
        from verf.scenes import build_scene

        print(f"building scene {scene} ...", file=sys.stderr)
        built = build_scene(scene or "room")
        scene_map = None
        if map is not None and str(map) == "gaussians":
            from verf.maps.gaussians_from_mesh import cached_scene_splat_map

            print(f"converting the {built.name} mesh map to Gaussians (cached after the first time) ...", file=sys.stderr)
            scene_map = cached_scene_splat_map(built)
        elif map is not None:
            from verf.io import load_map

            scene_map = load_map(str(map))
        source = SceneSource(built, scene_map=scene_map)
    results = run(source, cfg, out, command=_command_line(), overwrite=overwrite, view_indices=view_indices)
    for variant, v in results["variants"].items():
        print(f"\n{source.name}, {variant} variant ({n_tests} tests):")
        print(v["table_text"])
    print(f"\nreport: {out / 'report.md'}\nfigures: {out / 'figures'}")
    return 0


def demo(out: Path = Path("runs/demo"), n_tests: int = 40, seed: int = 0, workers: int = 0) -> int:
    """The main job on a built-in default: build the room scene, run the protocol's tests with every monitor, print the table.

    Needs no data download and no GPU; under a minute on two cores. The full-size run is
    `verf evaluate runs/room --scene room --n-tests 1000` (about 25 minutes on two cores).

    Args:
        out: Run folder (replaced if it exists).
        n_tests: Tests per variant (translation error only, and with up to 1 deg of rotation error too).
        seed: Seed of the tests and the sensor noise.
        workers: Parallel processes (0: every core).
    """
    import time

    from verf.evaluation import EvaluateConfig, SceneSource, evaluate as run
    from verf.scenes import build_scene

    t0 = time.time()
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

    altitude_experiment(out, error_m=error_m, seed=seed, workers=workers, command=_command_line(), overwrite=overwrite)
    print(f"figure: {out / 'altitude.png'}\nreport: {out / 'report.md'}")
    return 0


def scene_export(name: Annotated[str, tyro.conf.arg(metavar="NAME")], out: Annotated[Path, tyro.conf.arg(metavar="OUT")], /, n_images: int = 3, seed: int = 0) -> int:
    """Export a built-in scene for `verf check`: its map (.npz), a few sensor images with their true poses, intrinsics, and a wrong pose.

    Args:
        name: room, room-far, terrain or tiny.
        out: Folder to write.
        n_images: How many sensor images.
        seed: Seed of the sensor noise and of the wrong pose.
    """
    from verf.io import write_image
    from verf.maps.mesh import save_mesh
    from verf.scenes import build_scene

    scene = build_scene(name)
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
    print(f"wrote {out}: map.npz, intrinsics.json, sensor_K.png, pose_true/near/far_K.json (epsilon {scene.epsilon} {scene.units})")
    print(f"try: verf check {out}/sensor_0.png {out}/pose_near_0.json {out}/intrinsics.json {scene.epsilon} {out}/map.npz")
    return 0


def map_fit(dataset: Annotated[Path, tyro.conf.arg(metavar="DATASET")], out: Annotated[Path, tyro.conf.arg(metavar="OUT")], /, minutes: float = 20.0, held_out: bool = True, resume: bool = False) -> int:
    """Fit a learned map (multiplane image) to posed photos and save it as one file.

    Args:
        dataset: An LLFF scene folder, a NeX scene folder, or a transforms.json (or its folder).
        out: The map file to write (.pt); written atomically, so an interrupt leaves the last checkpoint.
        minutes: Training time budget.
        held_out: Keep every 8th view out of training (the protocol's held-out sensor views).
        resume: Continue from an existing file at OUT.
    """
    from verf.datasets import load_dataset
    from verf.maps.mpi_fit import MPIFitConfig, fit_mpi

    ds = load_dataset(dataset)
    train = ds.train_indices() if held_out else list(range(len(ds.world_from_cam)))
    fit_mpi(ds, MPIFitConfig(minutes=minutes), out, train_indices=train, progress=True, resume=resume)
    print(f"map written to {out}")
    return 0


def _command_line() -> str:
    return "verf " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def main(argv: list[str] | None = None) -> int:
    commands = {
        "check": check,
        "demo": demo,
        "evaluate": evaluate,
        "altitude": altitude,
        "scene-export": scene_export,
        "map-fit": map_fit,
        "monitor": __import__("verf.monitoring.cli", fromlist=["monitor"]).monitor,
    }
    try:
        rc = tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="verf",
                                                  description="verf: run-time verification of camera pose estimates.")
    except VerfError as e:
        print(f"verf: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("verf: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
