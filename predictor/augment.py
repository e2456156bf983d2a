"""Training augmentation that keeps the road geometry plausible.

Geometric: horizontal flip (roads are left/right symmetric enough; the ego lane moves to the
other side, which is still a plausible road) and a small zoom-in crop with a small shift.
No vertical flips and no rotations: the horizon and the road's vanishing geometry stay
where a forward camera puts them.  Photometric: brightness, contrast, gamma,
saturation and per-channel colour gain, Gaussian blur, Gaussian noise.

Each operation is a small pure function on uint8 arrays; :class:`Augmenter` draws the
parameters from a numpy ``Generator`` and applies the same geometry to the image and its
masks (nearest neighbour for masks).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from roadtrace.core.errors import ConfigError


def hflip(image: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(image[:, ::-1])


def zoom_crop(image: np.ndarray, scale: float, fy: float, fx: float, nearest: bool = False) -> np.ndarray:
    """Crop a window 1/scale of the image (top-left at fractions fy, fx of the slack) and
    resize it back to the full size.  scale >= 1 (zoom in only: no invented borders)."""
    h, w = image.shape[:2]
    ch, cw = max(1, int(round(h / scale))), max(1, int(round(w / scale)))
    y0 = int(round((h - ch) * fy))
    x0 = int(round((w - cw) * fx))
    crop = image[y0:y0 + ch, x0:x0 + cw]
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.resize(crop, (w, h), interpolation=interp)


def brightness_contrast(image: np.ndarray, brightness: float, contrast: float) -> np.ndarray:
    """out = (img - mean) * contrast + mean * brightness, per image."""
    x = image.astype(np.float32)
    mean = x.mean()
    x = (x - mean) * contrast + mean * brightness
    return np.clip(x, 0, 255).astype(np.uint8)


def gamma(image: np.ndarray, g: float) -> np.ndarray:
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** g, 0, 255).astype(np.uint8)
    return lut[image]


def saturation_gain(image: np.ndarray, saturation: float, gains: np.ndarray) -> np.ndarray:
    """Blend with the grey image (saturation 0 = grey) and scale R, G, B by ``gains``."""
    x = image.astype(np.float32)
    grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = grey[..., None] + (x - grey[..., None]) * saturation
    x = x * np.asarray(gains, np.float32).reshape(1, 1, 3)
    return np.clip(x, 0, 255).astype(np.uint8)


def blur(image: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma)


def noise(image: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    x = image.astype(np.float32) + rng.normal(0.0, std, size=image.shape).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Augmenter:
    """Random augmentation; each field is a probability or the half-width of a range."""

    hflip_p: float = 0.5
    zoom_p: float = 0.5
    max_zoom: float = 0.15  # scale drawn in [1, 1 + max_zoom]
    brightness: float = 0.25  # factor in [1 - b, 1 + b]
    contrast: float = 0.25
    gamma: float = 0.25  # exponent in [1 - g, 1 + g]
    saturation: float = 0.3
    color_gain: float = 0.08  # per-channel gain in [1 - c, 1 + c]
    blur_p: float = 0.2
    max_blur_sigma: float = 1.5
    noise_p: float = 0.3
    max_noise_std: float = 6.0  # grey levels

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"augment.{f.name}: must be a finite number >= 0, got {v!r}")
            if f.name.endswith("_p") and v > 1:
                raise ConfigError(f"augment.{f.name}: a probability must be <= 1, got {v}")
        for name in ("brightness", "contrast", "gamma", "saturation", "color_gain"):
            if getattr(self, name) >= 1:
                raise ConfigError(f"augment.{name}: must be < 1, got {getattr(self, name)}")
        if self.max_zoom > 0.5:
            raise ConfigError(f"augment.max_zoom: must be <= 0.5 (road geometry), got {self.max_zoom}")

    def __call__(
        self, image: np.ndarray, masks: list[np.ndarray], rng: np.random.Generator
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """Augment ``image`` (H, W, 3) uint8 and apply the same geometry to ``masks`` (H, W)."""
        masks = list(masks)
        if rng.random() < self.hflip_p:
            image = hflip(image)
            masks = [hflip(m) for m in masks]
        if self.max_zoom > 0 and rng.random() < self.zoom_p:
            scale = 1.0 + rng.uniform(0.0, self.max_zoom)
            fy, fx = rng.uniform(0.0, 1.0, size=2)
            image = zoom_crop(image, scale, fy, fx)
            masks = [zoom_crop(m, scale, fy, fx, nearest=True) for m in masks]
        b = 1.0 + rng.uniform(-self.brightness, self.brightness)
        c = 1.0 + rng.uniform(-self.contrast, self.contrast)
        image = brightness_contrast(image, b, c)
        image = gamma(image, 1.0 + rng.uniform(-self.gamma, self.gamma))
        s = 1.0 + rng.uniform(-self.saturation, self.saturation)
        gains = 1.0 + rng.uniform(-self.color_gain, self.color_gain, size=3)
        image = saturation_gain(image, s, gains)
        if self.max_blur_sigma > 0 and rng.random() < self.blur_p:
            image = blur(image, rng.uniform(0.3, max(0.3, self.max_blur_sigma)))
        if self.max_noise_std > 0 and rng.random() < self.noise_p:
            image = noise(image, rng.uniform(0.0, self.max_noise_std), rng)
        return image, masks
