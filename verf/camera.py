"""Pinhole intrinsics and image checks (PROTOCOL.md conventions).

Pixel coordinates are OpenCV's: (0, 0) is the centre of the top-left pixel.
The principal point is never assumed to be centred.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from verf.errors import InvalidImageError, InvalidInputError


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, image size."""

    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point x, pixels (OpenCV: 0 is the centre of the first column)."""
    cy: float
    """Principal point y, pixels."""
    width: int
    """Image width, pixels."""
    height: int
    """Image height, pixels."""

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in values):
            raise InvalidInputError(f"intrinsics must be finite, got fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise InvalidInputError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 8 or self.height < 8:
            raise InvalidInputError(
                f"image size must be whole pixels and at least 8x8, got {self.width}x{self.height}"
            )

    @property
    def K(self) -> np.ndarray:
        """The 3x3 calibration matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), the shape of an image of this camera."""
        return int(self.height), int(self.width)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera for an image resized to width x height.

        With pixel centres at integer coordinates, a pixel centre u maps to
        (u + 0.5) * s - 0.5 under a resize by s.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InvalidInputError(f"K must be 3x3, got shape {K.shape}")
        if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or abs(K[2, 2] - 1) > 1e-9:
            raise InvalidInputError("K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew)")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        try:
            return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))
        except KeyError as e:
            raise InvalidInputError(f"intrinsics need fx, fy, cx, cy, width, height; missing {e}") from None


def pixel_grid(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel-centre coordinates (u, v), each of shape (H, W), float64."""
    h, w = intrinsics.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return u, v


def check_image(image: object, name: str = "image", shape: tuple[int, int] | None = None) -> np.ndarray:
    """Validate an RGB image and return it as float32 (H, W, 3) in [0, 1].

    Accepts uint8 (scaled by 1/255) or float images. Raises InvalidImageError
    with an actionable message otherwise.
    """
    if not isinstance(image, np.ndarray):
        raise InvalidImageError(f"{name} must be a numpy array of shape (H, W, 3), got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidImageError(f"{name} must have shape (H, W, 3) RGB, got {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise InvalidImageError(f"{name} is {image.shape[1]}x{image.shape[0]} pixels; at least 8x8 is needed")
    if image.dtype == np.uint8:
        out = image.astype(np.float32) / 255.0
    elif np.issubdtype(image.dtype, np.floating):
        out = image.astype(np.float32, copy=False)
        if not np.all(np.isfinite(out)):
            raise InvalidImageError(f"{name} contains NaN or infinite values")
        if out.min() < -1e-3 or out.max() > 1.0 + 1e-3:
            raise InvalidImageError(
                f"{name} values must lie in [0, 1] (float) or be uint8; got range [{out.min():.3g}, {out.max():.3g}]"
            )
        if out.min() < 0.0 or out.max() > 1.0:
            out = np.clip(out, 0.0, 1.0)
    else:
        raise InvalidImageError(f"{name} must be float32 in [0, 1] or uint8, got dtype {image.dtype}")
    if shape is not None and out.shape[:2] != tuple(shape):
        raise InvalidImageError(
            f"{name} is {out.shape[1]}x{out.shape[0]} but the intrinsics say {shape[1]}x{shape[0]}; "
            "resize the image or scale the intrinsics with Intrinsics.scaled()"
        )
    return out
