"""Deterministic, vectorized procedural noise: 1-D smooth random functions and 2-D value noise."""
from __future__ import annotations

import zlib

import numpy as np


class Streams:
    """Named, independent random generators of one seed: ``streams("banks0")``.

    Every feature draws from its own stream, in order along the road, so a longer world (more
    frames) starts with exactly the same road, objects and drive as a shorter one."""

    def __init__(self, seed: int, domain: int):
        self.seed, self.domain = int(seed), int(domain)

    def __call__(self, name: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.domain, zlib.crc32(name.encode())])


def smooth_quantile(q: float) -> float:
    """The q-quantile of a ``Smooth1D`` value (a fixed reference sample, seed-independent)."""
    ref = Smooth1D(np.random.default_rng(20240213), 20000.0, 1.0)(np.linspace(0.0, 20000.0, 200001))
    return float(np.quantile(ref, q))


def smoothstep(x: np.ndarray) -> np.ndarray:
    """3x^2 - 2x^3 on [0, 1], clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class Smooth1D:
    """A smooth random function of one variable: uniform knots every ``scale``, cubic-Hermite
    (smoothstep) blended, values in [-1, 1]."""

    def __init__(self, rng: np.random.Generator, length: float, scale: float):
        if scale <= 0:
            raise ValueError(f"scale: must be > 0, got {scale}")
        self.scale = float(scale)
        n = int(np.ceil(max(length, 0.0) / scale)) + 3
        self.knots = rng.uniform(-1.0, 1.0, n)

    def __call__(self, s: np.ndarray) -> np.ndarray:
        u = np.clip(np.asarray(s, np.float64) / self.scale, 0.0, len(self.knots) - 1.000001)
        i = np.floor(u).astype(np.int64)
        f = smoothstep(u - i)
        return self.knots[i] * (1.0 - f) + self.knots[i + 1] * f


class ValueNoise2D:
    """Periodic value noise on a 256 x 256 lattice (period 256 cells), values in [-1, 1]."""

    SIZE = 256

    def __init__(self, rng: np.random.Generator):
        self.table = rng.uniform(-1.0, 1.0, self.SIZE * self.SIZE).astype(np.float32)

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """float32 noise at (x, y) (float32 or float64 inputs)."""
        x = np.asarray(x)
        y = np.asarray(y)
        xf = np.floor(x)
        yf = np.floor(y)
        fx = (x - xf).astype(np.float32, copy=False)
        fy = (y - yf).astype(np.float32, copy=False)
        m = self.SIZE - 1
        ix = xf.astype(np.int32) & m
        iy = (yf.astype(np.int32) & m) * self.SIZE
        ix1 = (ix + 1) & m
        iy1 = (iy + self.SIZE) & (self.SIZE * self.SIZE - 1)
        t = self.table
        a = t[iy + ix]
        b = t[iy + ix1]
        c = t[iy1 + ix]
        d = t[iy1 + ix1]
        sx = fx * fx * (3.0 - 2.0 * fx)
        sy = fy * fy * (3.0 - 2.0 * fy)
        return a + (b - a) * sx + (c - a) * sy + (a - b - c + d) * (sx * sy)

    def fbm(
        self,
        x: np.ndarray,
        y: np.ndarray,
        octaves: int = 4,
        gain: float = 0.5,
        footprint: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """Sum of ``octaves`` octaves (frequency doubling); ``footprint`` (in the units of x, y,
        per sample) fades out octaves finer than the sampling, so distant texture does not alias.
        Normalised so the result stays within about [-1, 1]."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        out = np.zeros(np.broadcast(x, y).shape, np.float32)
        amp, freq, total = 1.0, 1.0, 0.0
        for o in range(octaves):
            n = self(x * freq + 17.3 * o, y * freq - 31.7 * o)
            if footprint is not None:
                w = np.clip(2.0 - 4.0 * np.asarray(footprint) * freq, 0.0, 1.0).astype(np.float32)
                n = n * w
            out += amp * n
            total += amp
            amp *= gain
            freq *= 2.0
        return out / np.float32(total)
