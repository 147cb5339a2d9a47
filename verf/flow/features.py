"""Sparse points from good-features-to-track (Shi and Tomasi 1994) and flow sampled at them."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from verf.config_checks import check_types
from verf.flow.classical import to_gray_u8


@dataclass(frozen=True)
class FeatureConfig:
    """Good-features-to-track on the rendered image."""

    max_corners: int = 600
    """Most points to keep."""
    quality_level: float = 0.005
    """Minimal accepted corner quality, relative to the best corner."""
    min_distance: float = 8.0
    """Minimum distance between points, pixels."""
    block_size: int = 5
    """Window of the corner (minimum-eigenvalue) measure, pixels."""
    border: int = 6
    """Points closer than this to the image edge are dropped (flow is poor there)."""

    def __post_init__(self) -> None:
        check_types(self)


def good_features(image: np.ndarray, config: FeatureConfig = FeatureConfig(), mask: np.ndarray | None = None) -> np.ndarray:
    """Corner locations (N, 2) float64 in OpenCV pixel coordinates; N may be 0."""
    gray = to_gray_u8(image)
    h, w = gray.shape
    m = np.zeros((h, w), np.uint8)
    b = config.border
    if h > 2 * b and w > 2 * b:
        m[b : h - b, b : w - b] = 255
    if mask is not None:
        m &= np.where(mask, 255, 0).astype(np.uint8)
    pts = cv2.goodFeaturesToTrack(
        gray, maxCorners=config.max_corners, qualityLevel=config.quality_level, minDistance=config.min_distance,
        mask=m, blockSize=config.block_size,
    )
    if pts is None:
        return np.zeros((0, 2))
    return pts.reshape(-1, 2).astype(np.float64)


def sample_flow(flow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear flow (N, 2) at points (N, 2) of a flow field (H, W, 2)."""
    if len(points) == 0:
        return np.zeros((0, 2))
    mx = points[:, 0].astype(np.float32).reshape(-1, 1)
    my = points[:, 1].astype(np.float32).reshape(-1, 1)
    out = cv2.remap(flow, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 2).astype(np.float64)
