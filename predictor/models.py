"""Road segmenters: an architecture registry over torchvision's segmentation builders.

Every architecture predicts **one road logit per pixel** (``num_classes=1``; sigmoid gives the
road probability, BCE trains it).  One logit rather than two softmax classes: the task is
binary, the ONNX graph's ``probability`` output is then a plain sigmoid, and half the head's
last layer.  Auxiliary heads are off (``aux_loss=False``).

No weights are ever downloaded: the builders are called with ``weights=None`` and
``weights_backbone=None``.  Pretrained weights come only from a local file
(:func:`load_weights_file`): a torchvision ImageNet backbone ``state_dict`` (resnet50 or
mobilenet_v3_large) or a full segmentation checkpoint (roadtrace's own or a torchvision
segmentation ``state_dict``).

>>> seg = build_segmenter("lraspp_mobilenet_v3_large")
>>> logits = seg(torch.rand(1, 3, 64, 160))      # (1, 64, 160)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import torch
from torch import nn
from torchvision.models import segmentation as tv_seg

from roadtrace.core.errors import RoadtraceError
from roadtrace.core.registry import Registry

# ImageNet statistics of torchvision's backbones, applied to RGB in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class WeightsError(RoadtraceError):
    """A weights file cannot be read or does not fit the architecture."""


# --- backbone key mapping: ImageNet classifier state_dict -> segmentation model keys ---------


def _map_resnet(key: str) -> str | None:
    if key.startswith("fc."):
        return None  # the ImageNet classifier: not part of the segmentation backbone
    return "backbone." + key


def _map_mobilenet(key: str) -> str | None:
    if key.startswith("features."):
        return "backbone." + key[len("features."):]
    return None  # classifier.*


_BACKBONE_MAPPERS: dict[str, Callable[[str], str | None]] = {
    "resnet50": _map_resnet,
    "mobilenet_v3_large": _map_mobilenet,
}


@dataclass(frozen=True)
class ArchSpec:
    name: str
    builder: Callable[..., nn.Module]  # builder(num_classes=...) -> torchvision model
    backbone: str  # "resnet50" | "mobilenet_v3_large": which ImageNet state_dict fits
    description: str


_ARCH_REGISTRY = Registry("architecture", WeightsError)  # core.registry: the backbones' style too
ARCHS: dict[str, ArchSpec] = {}  # name -> spec, filled by @register_arch


def register_arch(name: str, backbone: str, description: str):
    """Decorator on a builder function ``builder(num_classes) -> torchvision model``."""
    if backbone not in _BACKBONE_MAPPERS:
        raise ValueError(f"arch {name!r}: unknown backbone kind {backbone!r}")

    def deco(builder):
        _ARCH_REGISTRY.register(name, backbone=backbone, description=description)(builder)
        ARCHS[name] = ArchSpec(name, builder, backbone, description)
        return builder

    return deco


def list_archs() -> list[str]:
    return _ARCH_REGISTRY.names()


@register_arch("deeplabv3_resnet50", "resnet50", "DeepLabv3, ResNet50 backbone (the paper's model)")
def _deeplabv3_resnet50(num_classes: int) -> nn.Module:
    return tv_seg.deeplabv3_resnet50(
        weights=None, weights_backbone=None, num_classes=num_classes, aux_loss=False
    )


@register_arch("deeplabv3_mobilenet_v3_large", "mobilenet_v3_large",
               "DeepLabv3, MobileNetV3-Large backbone (embedded CPUs)")
def _deeplabv3_mobilenet_v3_large(num_classes: int) -> nn.Module:
    return tv_seg.deeplabv3_mobilenet_v3_large(
        weights=None, weights_backbone=None, num_classes=num_classes, aux_loss=False
    )


@register_arch("lraspp_mobilenet_v3_large", "mobilenet_v3_large",
               "LR-ASPP, MobileNetV3-Large backbone (the fastest)")
def _lraspp_mobilenet_v3_large(num_classes: int) -> nn.Module:
    return tv_seg.lraspp_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=num_classes)


class RoadSegmenter(nn.Module):
    """A torchvision segmentation model with the normalisation in front and one road logit out.

    forward(images) takes float RGB ``(N, 3, H, W)`` in [0, 1] and returns logits ``(N, H, W)``.
    ``self.net`` is the torchvision model; its ``state_dict`` is what checkpoints store.
    """

    def __init__(self, net: nn.Module, arch: str):
        super().__init__()
        self.net = net
        self.arch = arch
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)
        return self.net(x)["out"][:, 0]


def arch_spec(arch: str) -> ArchSpec:
    try:
        _ARCH_REGISTRY.entry(arch)
    except WeightsError as e:
        raise WeightsError("arch", e.reason()) from None
    return ARCHS[arch]


def build_segmenter(arch: str = "deeplabv3_resnet50", *, weights: str | Path | None = None) -> RoadSegmenter:
    """Build ``arch`` (``create_*`` of the registry) with random weights, then load ``weights``
    (a local file) if given."""
    arch_spec(arch)
    seg = RoadSegmenter(_ARCH_REGISTRY.create(arch, num_classes=1), arch)
    if weights is not None:
        load_weights_file(seg, weights)
    return seg


# --- weights files ---------------------------------------------------------------------------


@dataclass(frozen=True)
class LoadReport:
    kind: str  # "backbone" | "segmentation"
    loaded: int  # tensors loaded
    skipped: tuple[str, ...]  # head tensors of another shape (e.g. 21 COCO classes), kept random


def _read_state(path: Path) -> tuple[Mapping[str, torch.Tensor], str | None]:
    if not path.is_file():
        raise WeightsError(f"weights file {path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors, zip errors, foreign classes
        raise WeightsError(
            f"weights file {path}: not a loadable torch state_dict ({type(e).__name__}: {str(e)[:200]})"
        ) from None
    arch = None
    if isinstance(obj, Mapping) and obj.get("format") == "roadtrace-segmenter":
        arch = obj.get("arch")
        obj = obj.get("state_dict")
    elif isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping) or not obj or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise WeightsError(f"weights file {path}: does not hold a state_dict of named tensors")
    state = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in obj.items()}
    return state, arch


def _problems(what: str, keys: list[str]) -> str:
    more = f" (+{len(keys) - 5} more)" if len(keys) > 5 else ""
    return f"{what}: {', '.join(keys[:5])}{more}"


def load_weights_file(seg: RoadSegmenter, path: str | Path) -> LoadReport:
    """Load a local weights file into ``seg``; a file that does not fit raises WeightsError.

    * An ImageNet backbone ``state_dict`` (torchvision ``resnet50()`` / ``mobilenet_v3_large()``
      keys): every backbone tensor must be present with the right shape; the ImageNet
      classifier is ignored; the segmentation head stays random.
    * A segmentation ``state_dict`` (keys ``backbone.*``, ``classifier.*``, e.g. a roadtrace
      checkpoint or a torchvision COCO model): the backbone must fit exactly; head tensors
      of another shape (another class count) are skipped and reported; ``aux_classifier.*``
      is ignored.
    """
    path = Path(path)
    spec = arch_spec(seg.arch)
    state, file_arch = _read_state(path)
    if file_arch is not None and file_arch != seg.arch:
        raise WeightsError(f"weights file {path}: a {file_arch} checkpoint, not {seg.arch}")
    target = seg.net.state_dict()
    segmentation = any(k.startswith("backbone.") for k in state)  # ImageNet classifiers have none
    if segmentation:
        kind = "segmentation"
        mapped = {k: v for k, v in state.items() if not k.startswith("aux_classifier.")}
    else:
        kind = "backbone"
        mapper = _BACKBONE_MAPPERS[spec.backbone]
        mapped = {}
        for k, v in state.items():
            new = mapper(k)
            if new is not None:
                mapped[new] = v
        if not mapped:
            raise WeightsError(
                f"weights file {path}: no {spec.backbone} backbone tensors in it "
                f"({seg.arch} needs a torchvision {spec.backbone} state_dict)"
            )
    where = f"weights file {path} does not fit {seg.arch} ({spec.backbone} backbone)"
    unexpected = sorted(k for k in mapped if k not in target)
    if unexpected:
        raise WeightsError(f"{where}: {_problems('unexpected tensors', unexpected)}")
    backbone_keys = [k for k in target if k.startswith("backbone.")]
    missing = [k for k in backbone_keys if k not in mapped]
    if missing:
        raise WeightsError(f"{where}: {_problems('missing backbone tensors', missing)}")
    bad_shape = [
        f"{k} {tuple(mapped[k].shape)} != {tuple(target[k].shape)}"
        for k in backbone_keys
        if mapped[k].shape != target[k].shape
    ]
    if bad_shape:
        raise WeightsError(f"{where}: {_problems('backbone shape mismatch', bad_shape)}")
    skipped = tuple(sorted(k for k, v in mapped.items() if v.shape != target[k].shape))
    merged = dict(target)
    for k, v in mapped.items():
        if k not in skipped:
            merged[k] = v.to(target[k].dtype)
    seg.net.load_state_dict(merged, strict=True)
    return LoadReport(kind, len(mapped) - len(skipped), skipped)


class ContractSegmenter(nn.Module):
    """The segmenter as the ONNX contract shapes it (docs/CONTRACTS.md).

    forward(image) takes uint8 RGB ``(N, H, W, 3)`` (NHWC) and returns ``probability`` float32
    ``(N, H, W)`` and ``mask`` uint8 ``(N, H, W)`` (1 where probability > threshold).  The
    scaling to [0, 1] and the ImageNet normalisation happen inside.  ``dtype`` is the compute
    precision (float16 for an fp16 export); the probability always comes out float32.
    """

    def __init__(self, seg: RoadSegmenter, threshold: float = 0.5, dtype: torch.dtype = torch.float32):
        super().__init__()
        if not 0 < threshold < 1:
            raise ValueError(f"threshold: must lie in (0, 1), got {threshold}")
        self.seg = seg
        self.threshold = float(threshold)
        self.dtype = dtype

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = image.permute(0, 3, 1, 2).to(self.dtype) / 255.0
        probability = torch.sigmoid(self.seg(x)).to(torch.float32)
        mask = (probability > self.threshold).to(torch.uint8)
        return probability, mask
