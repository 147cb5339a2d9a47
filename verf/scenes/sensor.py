"""Make a rendered image look like a photo: the ways a real camera image differs from
a map's render (exposure, white balance, gamma, blur, noise, JPEG compression)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from verf.config_checks import check_types


@dataclass(frozen=True)
class SensorModel:
    """Ranges from which each sensor image's degradations are drawn."""

    exposure: tuple[float, float] = (0.8, 1.2)
    """Multiplicative gain."""
    white_balance: float = 0.06
    """Per-channel gain jitter (fraction)."""
    gamma: tuple[float, float] = (0.9, 1.1)
    blur_sigma: tuple[float, float] = (0.3, 0.9)
    """Gaussian blur, pixels (optics, motion)."""
    noise_std: tuple[float, float] = (0.005, 0.02)
    """Additive Gaussian read noise, in [0, 1] intensity units."""
    jpeg_quality: tuple[int, int] = (70, 95)

    def __post_init__(self) -> None:
        check_types(self)

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """float32 RGB (H, W, 3) in [0, 1] -> degraded float32 RGB in [0, 1]."""
        img = image.astype(np.float32)
        gain = rng.uniform(*self.exposure) * (1.0 + rng.uniform(-self.white_balance, self.white_balance, 3))
        img = np.clip(img * gain.astype(np.float32), 0.0, 1.0) ** np.float32(rng.uniform(*self.gamma))
        s = rng.uniform(*self.blur_sigma)
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=s, sigmaY=s)
        img = img + rng.normal(0.0, rng.uniform(*self.noise_std), img.shape).astype(np.float32)
        u8 = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
        q = int(rng.integers(self.jpeg_quality[0], self.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return out.astype(np.float32) / 255.0
