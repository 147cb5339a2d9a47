"""Pinhole intrinsics and image checks (docs/conventions.md).

Pixel coordinates are OpenCV's: (0, 0) is the centre of the top-left pixel.
The principal point is never assumed to be centred.

:class:`Intrinsics` validates its fields when it is built, so that a bad camera
fails where it is made, with a message that names the field, and never deep
inside a renderer: width and height must be whole numbers (``252.0`` is fine,
``252.7`` is an error, never truncated), focal lengths finite and positive,
the principal point finite; booleans, strings, complex numbers and None are
refused. Values are stored as Python ``float`` and ``int``.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from verf.errors import InvalidImageError, InvalidInputError, real_array

MIN_SIZE = 8
"""Smallest image side, pixels (flow and features need a few pixels)."""
MAX_SIZE = 32768
"""Largest image side, pixels (OpenCV's remap and most image codecs stop near 2^15)."""
MAX_PIXELS = 1 << 27
"""Largest width * height (134 M pixels); a render holds several float arrays per pixel."""
FOCAL_RANGE = (1e-3, 1e9)
"""Accepted focal lengths, pixels: outside it K^-1 or the projection overflows float32 renderers."""
MAX_PRINCIPAL = 1e9
"""Largest |cx|, |cy|, pixels."""
FIELDS = ("fx", "fy", "cx", "cy", "width", "height")


def _describe(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def real_number(value: object, name: str) -> float:
    """``value`` as a finite Python float, or InvalidInputError. Bool, str, bytes, complex and None are refused."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a real number, got {type(value).__name__} {_describe(value)}")
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidInputError(f"{name} must be a finite real number, got {_describe(value)}") from None
    if not math.isfinite(out):
        raise InvalidInputError(f"{name} must be finite, got {_describe(value)}")
    return out


def whole_number(value: object, name: str) -> int:
    """An integral ``value`` (int, numpy integer, or a float with no fractional part) as int; else InvalidInputError."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise InvalidInputError(f"{name} must be a whole number of pixels, got {type(value).__name__} {_describe(value)}")
    if isinstance(value, numbers.Integral):
        return int(value)
    x = real_number(value, name)
    if not x.is_integer():
        raise InvalidInputError(
            f"{name} must be a whole number of pixels, got {x!r}; verf does not truncate it: pass the image's real size"
        )
    return int(x)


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
        lo, hi = FOCAL_RANGE
        for name in ("fx", "fy"):
            f = real_number(getattr(self, name), f"intrinsics {name}")
            if not lo <= f <= hi:
                raise InvalidInputError(
                    f"intrinsics {name} must be a positive focal length in pixels between {lo:g} and {hi:g}, got {f!r}"
                )
            object.__setattr__(self, name, f)
        for name in ("cx", "cy"):
            c = real_number(getattr(self, name), f"intrinsics {name}")
            if abs(c) > MAX_PRINCIPAL:
                raise InvalidInputError(f"intrinsics {name} must lie within +-{MAX_PRINCIPAL:g} pixels, got {c!r}")
            object.__setattr__(self, name, c)
        for name in ("width", "height"):
            n = whole_number(getattr(self, name), f"intrinsics {name}")
            if not MIN_SIZE <= n <= MAX_SIZE:
                raise InvalidInputError(
                    f"intrinsics {name} must be between {MIN_SIZE} and {MAX_SIZE} pixels, got {n}"
                )
            object.__setattr__(self, name, n)
        if self.width * self.height > MAX_PIXELS:
            raise InvalidInputError(
                f"image size {self.width}x{self.height} is over {MAX_PIXELS} pixels; check with a smaller image "
                "(Intrinsics.scaled)"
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
        w = whole_number(width, "scaled width")
        h = whole_number(height, "scaled height")
        if w < 1 or h < 1:
            raise InvalidInputError(f"scaled size must be positive, got {w}x{h}")
        sx, sy = w / self.width, h / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=w,
            height=h,
        )

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        """From a 3x3 calibration matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] and the image size."""
        M = real_array(K, "K (a 3x3 calibration matrix)", shape=(3, 3))
        if abs(M[0, 1]) > 1e-9 or abs(M[1, 0]) > 1e-9 or abs(M[2, 0]) > 1e-9 or abs(M[2, 1]) > 1e-9 \
                or abs(M[2, 2] - 1) > 1e-9:
            raise InvalidInputError("K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew, last row 0 0 1)")
        return cls(float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2]), width, height)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: object) -> "Intrinsics":
        """From a mapping with numbers fx, fy, cx, cy, width, height (other keys are ignored)."""
        if not isinstance(d, Mapping):
            raise InvalidInputError(
                f"intrinsics must be a JSON object / dict with fx, fy, cx, cy, width, height; got {type(d).__name__}"
            )
        missing = [k for k in FIELDS if k not in d]
        if missing:
            raise InvalidInputError(f"intrinsics need fx, fy, cx, cy, width, height; missing {', '.join(missing)}")
        return cls(*(d[k] for k in FIELDS))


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
    if shape is not None and image.shape[:2] != tuple(shape):
        raise InvalidImageError(
            f"{name} is {image.shape[1]}x{image.shape[0]} but the intrinsics say {shape[1]}x{shape[0]}; "
            "resize the image or scale the intrinsics with Intrinsics.scaled()"
        )
    if image.dtype == np.uint8:
        out = image.astype(np.float32) / 255.0
    elif np.issubdtype(image.dtype, np.floating):
        if not np.all(np.isfinite(image)):
            raise InvalidImageError(f"{name} contains NaN or infinite values")
        out = image.astype(np.float32, copy=False)
        if out.min() < -1e-3 or out.max() > 1.0 + 1e-3:
            raise InvalidImageError(
                f"{name} values must lie in [0, 1] (float) or be uint8; got range [{out.min():.3g}, {out.max():.3g}]"
            )
        if out.min() < 0.0 or out.max() > 1.0:
            out = np.clip(out, 0.0, 1.0)
    else:
        raise InvalidImageError(f"{name} must be float32 in [0, 1] or uint8, got dtype {image.dtype}")
    return out
