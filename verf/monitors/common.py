"""Configuration and steps that the three monitors share."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from verf.camera import Intrinsics
from verf.flow import FeatureConfig, FlowBackend, good_features, make_flow, sample_flow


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
