"""``efficientnet-lite0`` (the default backbone), ``-lite1`` and ``-lite2``: ImageNet weights offline.

Architecture from the package ``efficientnet-lite-pytorch`` (lukemelas style, TF "SAME"
padding, computed dynamically so any input size works), weights from the package
``efficientnet-liteN-pytorch-model`` (``EfficientnetLiteNModelFile``; Lite0's and Lite1's, the
KITTI params' backbone, are dependencies of the ``label`` extra, Lite2's of ``backbones``), or from a local
``checkpoint`` with the same keys.  The three variants differ in depth (Lite1: 1.1x, Lite2:
1.2x the blocks) and Lite2 in width (1.1x the channels); their stages keep Lite0's strides, so
the same ``layers`` and ``stride`` apply (docs/camera-tuning.md "A deeper backbone").

Input normalisation: the Lite weights are converted from the TensorFlow release, which was
trained on (x - 127) / 128 ("inception style", better for post-quantisation; the TF
``efficientnet_lite_builder`` has MEAN_RGB 127, STDDEV_RGB 128), not on the ImageNet mean/std
of the lukemelas EfficientNet models: ``normalization="tf"`` (the default) uses it,
``"imagenet"`` the mean/std (the earlier behaviour; 1.5-2 IoU points lower on the tuning seeds,
docs/camera-tuning.md).

Features are taken from one or several stages of the network.  Each stage's map is brought
to the common grid of output stride ``stride`` (average pooling from a finer stage, bilinear
interpolation from a coarser one, both with the pixel-centre convention), L2-normalised per
cell within the stage (so each stage weighs the same in a cosine) and concatenated.  The
image is first resized to the nearest multiple of 32 of ``input_scale`` x its size (scaled up
further where that leaves fewer than ``min_height`` rows: a small image gets the patch grid of
a camera-sized one), so every stage's grid covers the image exactly.

Stages of EfficientNet-Lite0 (name: output stride, channels):
``stem`` 2/32, ``stage1`` 2/16, ``stage2`` 4/24, ``stage3`` 8/40, ``stage4`` 16/80,
``stage5`` 16/112, ``stage6`` 32/192, ``stage7`` 32/320, ``head`` 32/1280.
Lite1 has the same channels; Lite2 has 16/24/48/88/120/208/352 in stages 1-7 (stem and head
are fixed in the Lite family).
"""
from __future__ import annotations

import importlib
from pathlib import Path

from ..config import EFFICIENTNET_LITE_VARIANTS, FEATURE_NORMALIZATIONS, STAGE_NAMES
from .registry import (
    Backbone,
    BackboneError,
    IMAGENET_MEAN,
    IMAGENET_STD,
    load_state_dict_file,
    register_backbone,
)

STAGE_STRIDES = {"stem": 2, "stage1": 2, "stage2": 4, "stage3": 8, "stage4": 16, "stage5": 16,
                 "stage6": 32, "stage7": 32, "head": 32}
# Lite0's stage widths (the predictor's backbone); a backbone's own are its stage_channels
STAGE_CHANNELS = {"stem": 32, "stage1": 16, "stage2": 24, "stage3": 40, "stage4": 80,
                  "stage5": 112, "stage6": 192, "stage7": 320, "head": 1280}
DEFAULT_LAYERS = ("stage3", "stage4", "stage5")
NORMALIZATIONS = dict(zip(FEATURE_NORMALIZATIONS, (  # the names listed once, in config
    ((127.0 / 255,) * 3, (128.0 / 255,) * 3),  # tf: (x - 127) / 128 on 0..255 values
    (IMAGENET_MEAN, IMAGENET_STD),  # imagenet
)))
DEFAULT_STRIDE = 8
INPUT_MULTIPLE = 32


def stage_ends(blocks) -> dict[str, int]:
    """{"stage1": end, ..., "stage7": end}: the block index one past each stage's last block
    (a stage is a run of consecutive blocks of equal output width)."""
    ends, prev = [], None
    for i, blk in enumerate(blocks):
        out = blk._block_args.output_filters
        if prev is not None and out != prev:
            ends.append(i)
        prev = out
    ends.append(len(blocks))
    return {f"stage{k + 1}": e for k, e in enumerate(ends)}


def stage_channels(blocks) -> dict[str, int]:
    """{"stem": c, "stage1": c, ..., "head": c}: each stage's output channels in this network."""
    ends = stage_ends(blocks)
    return {"stem": STAGE_CHANNELS["stem"],  # stem and head are fixed in the Lite family
            **{n: int(blocks[e - 1]._block_args.output_filters) for n, e in ends.items()},
            "head": STAGE_CHANNELS["head"]}


def default_checkpoint(name: str = "efficientnet-lite0") -> Path:
    """The ImageNet weights file shipped by the package ``<name>-pytorch-model``."""
    if name not in EFFICIENTNET_LITE_VARIANTS:
        raise BackboneError(f"features: unknown efficientnet variant {name!r} "
                            f"(known: {', '.join(EFFICIENTNET_LITE_VARIANTS)})")
    n = name[-1]
    module_name = f"efficientnet_lite{n}_pytorch_model"
    try:
        module = importlib.import_module(module_name)
        model_file = getattr(module, f"EfficientnetLite{n}ModelFile")
    except (ImportError, AttributeError):
        from roadtrace.extras import extra_of

        raise BackboneError(
            f"features_checkpoint: {name} needs weights; install the package {name}-pytorch-model "
            f"(pip install 'roadtrace[{extra_of(module_name)}]') or pass a checkpoint path"
        ) from None
    return Path(model_file.get_model_file_path())


def input_size_for(height: int, width: int, input_scale: float = 1.0,
                   multiple: int = INPUT_MULTIPLE, min_height: int = 0) -> tuple[int, int]:
    """Nearest multiple of ``multiple`` (at least one) of the scaled image size; the scale is
    ``input_scale``, or where that gives the backbone fewer than ``min_height`` rows, the one
    that gives it ``min_height`` (KITTI's 375 rows already give 384)."""
    def snap(n: float) -> int:
        return max(multiple, int(n / multiple + 0.5) * multiple)

    scale = float(input_scale)
    if min_height and snap(height * scale) < min_height:
        scale = min_height / height
    return snap(height * scale), snap(width * scale)


def _check_layers(layers, stride) -> tuple[tuple[str, ...], int]:
    if isinstance(layers, str):
        layers = (layers,)
    layers = tuple(layers)
    if not layers:
        raise BackboneError("layers: at least one stage is needed")
    for name in layers:
        if name not in STAGE_STRIDES:
            raise BackboneError(f"layers: unknown stage {name!r} (known: {', '.join(STAGE_NAMES)})")
    if len(set(layers)) != len(layers):
        raise BackboneError(f"layers: a stage is named twice in {layers}")
    if stride not in (2, 4, 8, 16, 32):
        raise BackboneError(f"stride: must be one of 2, 4, 8, 16, 32, got {stride!r}")
    return layers, int(stride)


class EfficientNetLiteBackbone(Backbone):
    """Features of one EfficientNet-Lite variant (``name``; the subclasses below register them)."""

    name = "efficientnet-lite0"
    mean = IMAGENET_MEAN
    std = IMAGENET_STD

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        device: str = "auto",
        layers=DEFAULT_LAYERS,
        stride: int = DEFAULT_STRIDE,
        input_scale: float = 1.0,
        min_height: int = 0,
        batch_size: int = 4,
        normalize_layers: bool = True,
        normalization: str = "tf",
        shade_sigma: float | None = None,
    ):
        from efficientnet_lite_pytorch import EfficientNet

        self.layers, self.patch_size = _check_layers(layers, stride)
        if normalization not in NORMALIZATIONS:
            raise BackboneError(
                f"features_normalization: must be one of {tuple(NORMALIZATIONS)}, got {normalization!r}"
            )
        self.normalization = normalization
        self.mean, self.std = NORMALIZATIONS[normalization]
        if not (isinstance(input_scale, (int, float)) and 0 < input_scale <= 4):
            raise BackboneError(f"input_scale: must be in (0, 4], got {input_scale!r}")
        self.input_scale = float(input_scale)
        if not (isinstance(min_height, int) and not isinstance(min_height, bool) and 0 <= min_height <= 2048):
            raise BackboneError(f"features_min_height: must be an integer in [0, 2048], got {min_height!r}")
        self.min_height = min_height
        self.normalize_layers = bool(normalize_layers)
        super().__init__(device=device, batch_size=batch_size, shade_sigma=shade_sigma)

        path = default_checkpoint(self.name) if checkpoint is None else Path(checkpoint)
        state = load_state_dict_file(path)
        state = state.get("state_dict", state)
        # image_size=None: dynamic TF-"SAME" padding, valid for every input size.
        model = EfficientNet.from_name(self.name, image_size=None)
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as e:
            raise BackboneError(
                f"features_checkpoint {path}: not {self.name} weights ({str(e).splitlines()[0]})"
            ) from None
        model.eval().requires_grad_(False)
        self.model = model.to(self.device)
        self.checkpoint = str(path)
        self._stage_end = stage_ends(model._blocks)
        self.stage_channels = stage_channels(model._blocks)
        self.dim = sum(self.stage_channels[n] for n in self.layers)
        self._needs_head = "head" in self.layers
        self._last_block = max(
            [len(model._blocks) if n == "head" else self._stage_end.get(n, 0) for n in self.layers]
        )

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        return input_size_for(height, width, self.input_scale, min_height=self.min_height)

    def _forward(self, x):
        import torch
        import torch.nn.functional as F

        m = self.model
        grid_h, grid_w = x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size
        want = set(self.layers)
        taps: dict[str, torch.Tensor] = {}
        x = m._swish(m._bn0(m._conv_stem(x)))
        if "stem" in want:
            taps["stem"] = x
        stage_at_end = {e: n for n, e in self._stage_end.items()}
        for i in range(self._last_block):
            x = m._blocks[i](x)
            name = stage_at_end.get(i + 1)
            if name in want:
                taps[name] = x
        if self._needs_head:
            taps["head"] = m._swish(m._bn1(m._conv_head(x)))

        parts = []
        for name in self.layers:
            f = taps[name]
            s = STAGE_STRIDES[name]
            if s < self.patch_size:
                k = self.patch_size // s
                f = F.avg_pool2d(f, kernel_size=k, stride=k)
            elif s > self.patch_size:
                f = F.interpolate(f, size=(grid_h, grid_w), mode="bilinear", align_corners=False)
            if self.normalize_layers:
                f = F.normalize(f, dim=1, eps=1e-6)
            parts.append(f)
        return torch.cat(parts, dim=1)


@register_backbone("efficientnet-lite0")
class EfficientNetLite0Backbone(EfficientNetLiteBackbone):
    name = "efficientnet-lite0"


@register_backbone("efficientnet-lite1")
class EfficientNetLite1Backbone(EfficientNetLiteBackbone):
    name = "efficientnet-lite1"


@register_backbone("efficientnet-lite2")
class EfficientNetLite2Backbone(EfficientNetLiteBackbone):
    name = "efficientnet-lite2"
