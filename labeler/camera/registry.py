"""Feature backbones behind one interface, chosen by name (as timm does).

    >>> from labeler.camera import create_backbone, list_backbones
    >>> list_backbones()
    ['dinov2', 'efficientnet-lite0', 'efficientnet-lite1', 'efficientnet-lite2']
    >>> bb = create_backbone("efficientnet-lite0", device="cpu")
    >>> feats = bb.features(images)          # uint8 (B, H, W, 3) RGB -> float32 (B, h, w, D)

The patch-grid contract every backbone keeps: the (h, w) grid of ``features`` covers the
*whole* image uniformly, so feature cell (r, c) describes image rows
[r * H / h, (r + 1) * H / h) and columns [c * W / w, (c + 1) * W / w), its centre at
((c + 0.5) * W / w - 0.5, (r + 0.5) * H / h - 0.5) in pixel-centre coordinates.  This is the
convention of ``cv2.resize`` (INTER_AREA to reduce a mask to the grid, INTER_LINEAR to bring a
patch label back), which ``labeler.camera.prototype`` and ``labeler.camera.label`` rely on.
A backbone resizes the image to its own input size first (a multiple of its patch size), so
the grid never drops a border strip of the image.
"""
from __future__ import annotations

import abc
from pathlib import Path

import numpy as np

from roadtrace.core.errors import ConfigError
from roadtrace.core.registry import Registry

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BackboneError(ConfigError):
    """A backbone cannot be created or fed: unknown name, bad checkpoint, bad input."""


BACKBONES = Registry("backbone", BackboneError)  # core.registry: the one registry style
_REGISTRY = BACKBONES.entries
_BUILTIN_MODULES = ("roadtrace.labeler.camera.efficientnet", "roadtrace.labeler.camera.dinov2")


def register_backbone(name: str):
    """Class/factory decorator: make ``create_backbone(name, ...)`` build it."""
    return BACKBONES.register(name)


def _ensure_builtins() -> None:
    import importlib

    for mod in _BUILTIN_MODULES:
        importlib.import_module(mod)


def list_backbones() -> list[str]:
    """The registered backbone names, sorted."""
    _ensure_builtins()
    return BACKBONES.names()


def create_backbone(
    name: str, checkpoint: str | Path | None = None, device: str = "auto", **kw
) -> "Backbone":
    """Build the backbone registered as ``name``.

    ``checkpoint``: a local weights file (``None``: the backbone's own default, if it has one).
    ``device``: ``auto`` (cuda when available), ``cpu``, ``cuda`` or ``cuda:N``.
    Further keyword arguments go to the backbone's constructor (e.g. ``layers``, ``stride``).
    """
    _ensure_builtins()
    try:
        entry = BACKBONES.entry(name)
    except BackboneError as e:
        raise BackboneError("features", e.reason()) from None
    return entry.builder(checkpoint=checkpoint, device=device, **kw)


def resolve_device(device: str | None) -> "torch.device":  # noqa: F821
    """``auto`` -> cuda if available else cpu; explicit names checked (``core.device``)."""
    import torch

    from roadtrace.core.device import cuda_count, resolve_device as resolve

    return torch.device(resolve(device, cuda_count(torch), "features_device", BackboneError))


def check_images(images) -> np.ndarray:
    """uint8 (B, H, W, 3) RGB (a single (H, W, 3) image becomes a batch of one)."""
    arr = np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise BackboneError(
            f"images: expected uint8 (B, H, W, 3) RGB, got {arr.dtype} {tuple(arr.shape)}"
        )
    if arr.shape[0] == 0 or arr.shape[1] < 1 or arr.shape[2] < 1:
        raise BackboneError(f"images: empty batch or image, shape {tuple(arr.shape)}")
    return arr


def check_checkpoint(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise BackboneError(f"features_checkpoint {p}: no such file")
    return p


def load_state_dict_file(path: str | Path) -> dict:
    """torch.load a weights file (tensors only) or fail naming the path."""
    import torch

    p = check_checkpoint(path)
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors, zip errors, unsafe objects
        raise BackboneError(
            f"features_checkpoint {p}: not a loadable torch weights file ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(obj, dict):
        raise BackboneError(
            f"features_checkpoint {p}: expected a state_dict (a mapping of names to tensors), "
            f"got {type(obj).__name__}"
        )
    return obj


def shade_normalize(x, sigma: float, max_gain: float = 4.0):
    """(B, 3, H, W) float in [0, 1] -> the same with each pixel's colour scaled by its image's
    mean luminance over a Gaussian of ``sigma`` image widths around it (gain clipped to
    [1 / ``max_gain``, ``max_gain``]), clipped to [0, 1]: shade and sun even out at scales above
    sigma, edges and textures below it stay.  The blur runs on an 8x smaller grid."""
    import torch
    import torch.nn.functional as F

    H, W = x.shape[-2:]
    y = 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]
    h, w = max(1, H // 8), max(1, W // 8)
    small = F.interpolate(y, size=(h, w), mode="area")
    s = max(sigma * w, 0.5)
    r = int(3 * s + 0.5)
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / s) ** 2)
    k = k / k.sum()
    blur = F.pad(small, (r, r, 0, 0), mode="replicate")
    blur = F.conv2d(blur, k.view(1, 1, 1, -1))
    blur = F.pad(blur, (0, 0, r, r), mode="replicate")
    blur = F.conv2d(blur, k.view(1, 1, -1, 1))
    local = F.interpolate(blur, size=(H, W), mode="bilinear", align_corners=False)
    gain = (y.mean(dim=(2, 3), keepdim=True) / local.clamp_min(1e-4)).clamp(1 / max_gain, max_gain)
    return (x * gain).clamp_(0.0, 1.0)


class Backbone(abc.ABC):
    """A frozen feature extractor: uint8 RGB images in, a float32 patch-grid out.

    Subclasses set ``name``, ``patch_size`` (image pixels per feature cell at the backbone's
    input resolution: its output stride), ``dim`` (D), ``mean``/``std`` (input normalisation)
    and implement ``input_size(H, W)`` and ``_forward(x)`` (normalised (B, 3, h_in, w_in)
    float tensor -> (B, D, h, w) tensor).
    """

    name: str = ""
    patch_size: int = 0
    dim: int = 0
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def __init__(self, device: str = "auto", batch_size: int = 4, shade_sigma: float | None = None):
        import torch

        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise BackboneError(f"features_batch_size: must be an integer >= 1, got {batch_size!r}")
        if shade_sigma is not None and not 0 < shade_sigma <= 1:
            raise BackboneError(f"features_shade_sigma: must be in (0, 1] or null, got {shade_sigma!r}")
        self.device = resolve_device(device)
        self.batch_size = batch_size
        self.shade_sigma = shade_sigma
        self._mean = torch.tensor(self.mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(self.std, dtype=torch.float32).view(1, 3, 1, 1)

    @property
    def stride(self) -> int:
        return self.patch_size

    @abc.abstractmethod
    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """(h_in, w_in) the image is resized to before the forward pass."""

    def grid_shape(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) of the patch grid for an (height, width) image."""
        hi, wi = self.input_size(height, width)
        return hi // self.patch_size, wi // self.patch_size

    @abc.abstractmethod
    def _forward(self, x):
        """Normalised (B, 3, h_in, w_in) float tensor on self.device -> (B, D, h, w)."""

    def preprocess(self, batch: np.ndarray):
        """uint8 (B, H, W, 3) -> normalised float (B, 3, h_in, w_in) on the device."""
        import torch
        import torch.nn.functional as F

        B, H, W, _ = batch.shape
        # A fresh array, never a view: a view's size-1 batch axis can have stride 0, which
        # makes torch run the resize and convolutions in another layout and the features
        # differ in the last bits; the same frame must give the same features on every path
        # (label_batch, warm_up), or resumed and parallel runs would not repeat a sequential one.
        x = torch.from_numpy(np.array(batch, order="C", copy=True)).to(self.device)
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
        hi, wi = self.input_size(H, W)
        if (hi, wi) != (H, W):
            x = F.interpolate(
                x, size=(hi, wi), mode="bilinear", align_corners=False,
                antialias=(hi < H or wi < W),
            )
        if self.shade_sigma is not None:
            x = shade_normalize(x, self.shade_sigma)
        return (x - self._mean.to(x.device)) / self._std.to(x.device)

    def features(self, images) -> np.ndarray:
        """uint8 (B, H, W, 3) RGB -> float32 (B, h, w, D) patch-grid features (see module doc)."""
        import torch

        arr = check_images(images)
        out = []
        with torch.inference_mode():
            for i in range(0, len(arr), self.batch_size):
                x = self.preprocess(arr[i : i + self.batch_size])
                f = self._forward(x)
                out.append(f.permute(0, 2, 3, 1).float().cpu().numpy())
        return np.ascontiguousarray(np.concatenate(out, axis=0), dtype=np.float32)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, patch_size={self.patch_size}, dim={self.dim}, device={self.device})"
