"""Method step 13: the fused soft label made binary, with a dense CRF or a threshold.

Dense CRF (Kraehenbuehl & Koltun 2011, ``pydensecrf``): two labels (background, road), unary
-log([1 - l, l]) (l clipped to [eps, 1 - eps]; NaN, "unknown", counts as 0.5), a Gaussian
pairwise term (sxy 5, compat 3) and a bilateral one (sxy 25, srgb 3, compat 4), 10 mean-field
iterations; road where its marginal wins.  Without CRF: road where l > 0.5.

Speed: the full CRF on a 1224x400 image costs about 1.3-1.8 s on one core, mostly building
the permutohedral lattices (halving the iterations saves only ~20 %).  ``mode="fast"`` runs
the same CRF on the image and label resized by ``scale`` (default ``FAST_SCALE`` = 0.4), with
both spatial widths (sxy) multiplied by ``scale`` so the kernels cover the same part of the
scene (srgb, a colour width, stays), then upsamples the road marginal bilinearly to full size
and takes argmax there: ~0.15-0.25 s, 1/8 to 1/11 of the full CRF's time.
``python -m bench.bench_camera`` measures both on the KITTI frame with realistic soft labels;
there the fast CRF's IoU to the road was not below the full CRF's (+0.1 to +0.5 IoU points)
and the two masks agree to ~98 % IoU.

If a config carries ``crf_mode`` / ``crf_scale`` (proposed LabelerConfig fields),
``binary_label`` uses them.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import CRF_MODES, LabelerConfig
FAST_SCALE = 0.4


class CRFError(ValueError):
    """Bad CRF input or parameter; the message names it."""


@dataclass(frozen=True)
class CRFParams:
    """The dense CRF's parameters; the defaults are LabelerConfig's (the paper's), listed there once."""

    iterations: int = LabelerConfig.crf_iterations
    gaussian_sxy: float = LabelerConfig.crf_gaussian_sxy
    gaussian_compat: float = LabelerConfig.crf_gaussian_compat
    bilateral_sxy: float = LabelerConfig.crf_bilateral_sxy
    bilateral_srgb: float = LabelerConfig.crf_bilateral_srgb
    bilateral_compat: float = LabelerConfig.crf_bilateral_compat

    @classmethod
    def from_config(cls, cfg) -> "CRFParams":
        """From a LabelerConfig's crf_* fields."""
        return cls(
            iterations=int(cfg.crf_iterations),
            gaussian_sxy=float(cfg.crf_gaussian_sxy),
            gaussian_compat=float(cfg.crf_gaussian_compat),
            bilateral_sxy=float(cfg.crf_bilateral_sxy),
            bilateral_srgb=float(cfg.crf_bilateral_srgb),
            bilateral_compat=float(cfg.crf_bilateral_compat),
        )


def threshold_label(label: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Without CRF: road where l > threshold (NaN, unknown, is not road)."""
    l = np.asarray(label, np.float32)
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(l, nan=0.0) > threshold


def unary_from_label(label: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """(H, W) road probability -> (2, H*W) float32 unary -log([1 - l, l]), clipped."""
    l = np.asarray(label, np.float32)
    l = np.clip(np.nan_to_num(l, nan=0.5), eps, 1.0 - eps)
    p = np.stack([1.0 - l, l]).reshape(2, -1)
    return np.ascontiguousarray(-np.log(p), dtype=np.float32)


def _check(image: np.ndarray, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    img = np.asarray(image)
    lab = np.asarray(label, np.float32)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise CRFError(f"image: expected (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
    if lab.shape != img.shape[:2]:
        raise CRFError(f"label: shape {lab.shape} differs from the image {img.shape[:2]}")
    return img, lab


def dense_crf_marginal(image: np.ndarray, label: np.ndarray, params: CRFParams = CRFParams(),
                       eps: float = 1e-5) -> np.ndarray:
    """(H, W) float32 road marginal of the dense CRF, at the image's own resolution."""
    import pydensecrf.densecrf as dcrf

    img, lab = _check(image, label)
    if params.iterations < 0:
        raise CRFError(f"crf_iterations: must be >= 0, got {params.iterations}")
    H, W = lab.shape
    d = dcrf.DenseCRF2D(W, H, 2)
    d.setUnaryEnergy(unary_from_label(lab, eps))
    d.addPairwiseGaussian(sxy=params.gaussian_sxy, compat=params.gaussian_compat)
    d.addPairwiseBilateral(sxy=params.bilateral_sxy, srgb=params.bilateral_srgb,
                           rgbim=np.ascontiguousarray(img), compat=params.bilateral_compat)
    Q = np.asarray(d.inference(int(params.iterations)), np.float32)
    return Q[1].reshape(H, W)


def scaled_params(params: CRFParams, scale: float) -> CRFParams:
    """The same CRF on an image resized by ``scale``: spatial widths scale, srgb does not."""
    return CRFParams(
        iterations=params.iterations,
        gaussian_sxy=params.gaussian_sxy * scale,
        gaussian_compat=params.gaussian_compat,
        bilateral_sxy=params.bilateral_sxy * scale,
        bilateral_srgb=params.bilateral_srgb,
        bilateral_compat=params.bilateral_compat,
    )


def crf_marginal(image: np.ndarray, label: np.ndarray, params: CRFParams = CRFParams(),
                 mode: str = "fast", scale: float | None = None) -> np.ndarray:
    """(H, W) road marginal: ``full`` resolution, or ``fast`` (CRF at ``scale``, upsampled)."""
    img, lab = _check(image, label)
    if mode not in CRF_MODES:
        raise CRFError(f"crf_mode: must be one of {CRF_MODES}, got {mode!r}")
    s = 1.0 if mode == "full" else (FAST_SCALE if scale is None else float(scale))
    if not 0 < s <= 1:
        raise CRFError(f"crf_scale: must be in (0, 1], got {scale}")
    H, W = lab.shape
    h, w = max(1, int(round(H * s))), max(1, int(round(W * s)))
    if (h, w) == (H, W):
        return dense_crf_marginal(img, lab, params)
    small_img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    small_lab = cv2.resize(np.nan_to_num(lab, nan=0.5), (w, h), interpolation=cv2.INTER_AREA)
    q = dense_crf_marginal(small_img, small_lab, scaled_params(params, s))
    return cv2.resize(q, (W, H), interpolation=cv2.INTER_LINEAR)


def crf_refine(image: np.ndarray, label: np.ndarray, params: CRFParams = CRFParams(),
               mode: str = "fast", scale: float | None = None) -> np.ndarray:
    """(H, W) bool road mask from the dense CRF (argmax of the two marginals)."""
    return crf_marginal(image, label, params, mode, scale) > 0.5


def binary_label(image: np.ndarray, label: np.ndarray, config=None, crf: bool | None = None,
                 mode: str | None = None, scale: float | None = None) -> np.ndarray:
    """Step 13 as configured: the CRF when ``crf`` (default ``config.crf``), else l > 0.5.

    ``mode``/``scale``: explicit arguments win, then ``config.crf_mode``/``crf_scale`` if the
    config has them, then ``"fast"`` at ``FAST_SCALE``.
    """
    if config is None:
        config = LabelerConfig()
    use_crf = config.crf if crf is None else bool(crf)
    if not use_crf:
        _check(image, label)
        return threshold_label(label)
    mode = mode or getattr(config, "crf_mode", None) or "fast"
    scale = getattr(config, "crf_scale", None) if scale is None else scale
    return crf_refine(image, label, CRFParams.from_config(config), mode, scale)
