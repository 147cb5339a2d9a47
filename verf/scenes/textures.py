"""Procedural tiling textures: band-limited fractal noise built in the Fourier domain,
so the tile wraps seamlessly and has no frequencies above what a texel can hold."""

from __future__ import annotations

import numpy as np


def fractal_noise(size: int, rng: np.random.Generator, channels: int = 3, beta: float = 1.6,
                  max_freq: float = 0.35, colour_mix: float = 0.5, min_freq: float = 0.0) -> np.ndarray:
    """Zero-mean periodic noise (size, size, channels), float32, unit std per channel.

    beta: spectral slope (power ~ 1/f^beta); max_freq: cut-off in cycles per texel.
    colour_mix: 0 grey, 1 independent channels.
    """
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where(f > 0, np.power(np.maximum(f, 1e-9), -beta / 2.0 - 0.5), 0.0)
    amp *= np.exp(-((f / max_freq) ** 4))  # soft band limit
    if min_freq > 0:
        amp *= 1.0 - np.exp(-((f / min_freq) ** 2))  # leave coarse scales to coarser layers
    shared = np.fft.irfft2(amp * np.exp(2j * np.pi * rng.random(amp.shape)), s=(size, size))
    out = []
    for _ in range(channels):
        own = np.fft.irfft2(amp * np.exp(2j * np.pi * rng.random(amp.shape)), s=(size, size))
        c = (1 - colour_mix) * shared + colour_mix * own
        out.append((c - c.mean()) / (c.std() + 1e-12))
    return np.stack(out, axis=-1).astype(np.float32)


def detail_texture(size: int, rng: np.random.Generator) -> np.ndarray:
    """Rich surface detail: fractal noise plus sharp-edged blobs (corners for feature tracking), zero mean."""
    base = fractal_noise(size, rng, beta=0.6, max_freq=0.3, min_freq=0.02)
    # A saturated second field gives edges and corners, like print, tiles or rocks.
    edges = fractal_noise(size, rng, beta=1.0, max_freq=0.15, colour_mix=0.4, min_freq=0.01)
    steps = np.tanh(4.0 * edges)
    tex = 0.16 * base + 0.16 * steps
    return (tex - tex.mean(axis=(0, 1))).astype(np.float32)


def blur_periodic(texture: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a tiling texture that keeps it tiling (wrap padding)."""
    import cv2

    pad = int(np.ceil(4 * sigma)) + 1
    padded = np.pad(texture, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
    return cv2.GaussianBlur(padded, (0, 0), sigma)[pad:-pad, pad:-pad]
