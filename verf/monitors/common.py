"""Configuration and steps that the three monitors share."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from verf.camera import Intrinsics
from verf.flow import FeatureConfig, FlowBackend, good_features, make_flow, sample_flow
from verf.monitors.base import Stopwatch, render_checked, unverified


@dataclass(frozen=True)
class FlowSettings:
    """Which dense flow the monitor uses, and the sparse points it samples."""

    backend: str = "dis"
    """Dense flow: dis (OpenCV DIS medium), dis-fast, dis-ultrafast, farneback, raft, raft-small."""
    raft_weights: str | None = None
    """Local path of torchvision RAFT weights (.pth); needed only for backend raft."""
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def build(self) -> FlowBackend:
        return make_flow(self.backend, self.raft_weights)


def track(flow: FlowBackend, image0: np.ndarray, image1: np.ndarray, points: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Where points of image0 went in image1 by dense flow; (points1 (N, 2), inside-image mask (N,))."""
    field_ = flow.flow(image0, image1)
    p1 = points + sample_flow(field_, points)
    inside = (
        np.all(np.isfinite(p1), axis=1)
        & (p1[:, 0] >= 0) & (p1[:, 0] <= intr.width - 1)
        & (p1[:, 1] >= 0) & (p1[:, 1] <= intr.height - 1)
    )
    return p1, inside


def features(image: np.ndarray, config: FeatureConfig) -> np.ndarray:
    return good_features(image, config)


def render_estimate_points(monitor: str, scene_map, intrinsics: Intrinsics, world_from_est: np.ndarray, epsilon: float,
                           config: FeatureConfig, min_features: int, cutoff: float, sw: Stopwatch):
    """Every monitor's first step: render at the estimate and pick good features on it.

    Returns (render, points, None), or (render, points, a 'cannot verify' verdict) when the
    render has too little texture to check anything.
    """
    with sw.stage("render"):
        I_est = render_checked(scene_map, intrinsics, world_from_est, "estimate")
    with sw.stage("geometry"):
        pts = features(I_est, config)
    n = len(pts)
    if n < min_features:
        return I_est, pts, unverified(monitor, epsilon, f"too few features on the render at the estimate ({n} < "
                                      f"{min_features}); the map shows no texture here", cutoff, n_features=n,
                                      times=sw.finish())
    return I_est, pts, None
