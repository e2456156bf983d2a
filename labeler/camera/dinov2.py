"""``dinov2``: the paper's backbone, DINOv2 ViT-g/14 with registers, from a LOCAL checkpoint.

Two checkpoint formats are read (the file's keys tell which):

* a timm state_dict of the ``vit_*_patch14_reg4_dinov2`` family (keys ``reg_token``,
  ``cls_token``, ``pos_embed`` without the class position, ``blocks.N.mlp.fc1``...);
* the original facebookresearch checkpoint (``dinov2_vitg14_reg4_pretrain.pth``: keys
  ``register_tokens``, ``mask_token``, ``pos_embed`` with the class position,
  ``blocks.N.mlp.w12``/``w3`` for the SwiGLU of ViT-g, possibly chunked ``blocks.C.N.``, possibly
  under ``model``/``state_dict``/``teacher`` and ``module.``/``backbone.`` prefixes).  It is
  converted to timm's keys as ``timm.models.vision_transformer._convert_dinov2`` does: the
  class position folds into ``cls_token``, ``register_tokens`` becomes ``reg_token``,
  ``w12``/``w3`` become ``fc1``/``fc2``.

The architecture is read from the checkpoint, so any size of the family works: embed dim
(``patch_embed.proj.weight``), depth (the ``blocks.N`` count), patch size, register count,
SwiGLU or GELU MLP and its width, layer scale, qkv bias; heads = dim / 64 (the head width of
every DINOv2 model) unless ``num_heads`` is given.

Input: the image is resized to ``input_size`` (H, W), default (392, 1218): the paper's
1224x400 input rounded down to multiples of the 14-px patch (the ViT needs whole patches), so
the 28 x 87 grid spans the whole image (grid contract in ``labeler.camera.registry``).
ImageNet mean/std.  The checkpoint's position embedding (37 x 37 for the 518-px release) is
resampled once, bicubic with antialiasing (as the original does for its register models), to
the input grid.  Output: the 1536-d (ViT-g) layer-normed last-layer patch tokens, class and
register tokens excluded.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

from .registry import (
    Backbone,
    BackboneError,
    IMAGENET_MEAN,
    IMAGENET_STD,
    load_state_dict_file,
    register_backbone,
)

DEFAULT_INPUT_SIZE = (392, 1218)  # (H, W): 400x1224 rounded down to multiples of 14
HEAD_DIM = 64
_REQUIRED = ("patch_embed.proj.weight", "pos_embed", "cls_token", "norm.weight",
             "blocks.0.attn.qkv.weight", "blocks.0.mlp.fc1.weight", "blocks.0.mlp.fc2.weight")
_DTYPES = {"float32": "float32", "fp32": "float32", "float16": "float16", "fp16": "float16",
           "bfloat16": "bfloat16", "bf16": "bfloat16"}


def _unwrap(sd: dict) -> dict:
    """Find the backbone's tensors inside common wrappers and strip common prefixes."""
    for key in ("model", "state_dict", "teacher", "student"):
        inner = sd.get(key)
        if isinstance(inner, dict) and inner:
            sd = inner
    keys = list(sd)
    for prefix in ("module.", "backbone.", "teacher.backbone.", "model."):
        if keys and all(k.startswith(prefix) for k in keys if not k.startswith("dino_head")):
            sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
            keys = list(sd)
    return sd


def checkpoint_format(sd: dict) -> str:
    """``"timm"`` or ``"dinov2"`` (the original facebookresearch keys)."""
    if "reg_token" in sd:
        return "timm"
    if "register_tokens" in sd or "mask_token" in sd or any(".mlp.w12." in k for k in sd):
        return "dinov2"
    return "timm"  # no registers, no mask token: the two formats coincide


def _unchunk(key: str) -> str:
    """``blocks.C.N.x`` (DINOv2 block chunks) -> ``blocks.N.x``; other keys unchanged."""
    return re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", key)


def dinov2_to_timm(sd: dict) -> dict:
    """Original DINOv2 keys -> timm's (mirrors timm's ``_convert_dinov2``), unchunking blocks."""
    out = {}
    sd = dict(sd)
    sd.pop("mask_token", None)
    if "register_tokens" in sd:
        # timm's reg models use no_embed_class: neither cls nor registers get a position,
        # so the class position is folded into the class token.
        out["reg_token"] = sd.pop("register_tokens")
        pos = sd.pop("pos_embed")
        out["cls_token"] = sd.pop("cls_token") + pos[:, :1]
        out["pos_embed"] = pos[:, 1:]
    for k, v in sd.items():
        k = _unchunk(k)
        k = re.sub(r"^(blocks\.\d+\.mlp\.)w12\.", r"\1fc1.", k)
        k = re.sub(r"^(blocks\.\d+\.mlp\.)w3\.", r"\1fc2.", k)
        out[k] = v
    return out


def to_timm_state_dict(sd: dict, path: str | Path = "<state_dict>") -> tuple[dict, str]:
    """Any supported checkpoint -> (timm-keyed state_dict without head, format name)."""
    sd = _unwrap(sd)
    fmt = checkpoint_format(sd)
    if fmt == "dinov2":
        sd = dinov2_to_timm(sd)
    else:
        sd = {_unchunk(k): v for k, v in sd.items()}
    sd = {k: v for k, v in sd.items() if not k.startswith(("head.", "dino_head.", "ibot_head."))}
    missing = [k for k in _REQUIRED if k not in sd]
    if missing:
        raise BackboneError(
            f"features_checkpoint {path}: not a DINOv2 ViT checkpoint (missing keys: {', '.join(missing)})"
        )
    return sd, fmt


def infer_architecture(sd: dict, path: str | Path = "<state_dict>", num_heads: int | None = None) -> dict:
    """VisionTransformer kwargs from a timm-keyed DINOv2 state_dict."""
    import torch.nn as nn
    from timm.layers import SwiGLUPacked

    pw = sd["patch_embed.proj.weight"]
    if pw.ndim != 4 or pw.shape[-1] != pw.shape[-2]:
        raise BackboneError(f"features_checkpoint {path}: patch_embed.proj.weight has shape {tuple(pw.shape)}")
    dim, patch = int(pw.shape[0]), int(pw.shape[-1])
    depth = 1 + max(int(m.group(1)) for k in sd if (m := re.match(r"^blocks\.(\d+)\.", k)))
    if num_heads is None:
        if dim % HEAD_DIM:
            raise BackboneError(
                f"features_checkpoint {path}: embed dim {dim} is not a multiple of {HEAD_DIM}; pass num_heads"
            )
        num_heads = dim // HEAD_DIM
    fc1 = sd["blocks.0.mlp.fc1.weight"]
    fc2 = sd["blocks.0.mlp.fc2.weight"]
    hidden = int(fc1.shape[0])
    glu = int(fc2.shape[1]) * 2 == hidden
    reg = int(sd["reg_token"].shape[1]) if "reg_token" in sd else 0
    kw = dict(
        patch_size=patch, embed_dim=dim, depth=depth, num_heads=int(num_heads),
        mlp_ratio=(hidden + 0.5) / dim,  # int(dim * ratio) == hidden exactly
        qkv_bias="blocks.0.attn.qkv.bias" in sd,
        init_values=1e-5 if "blocks.0.ls1.gamma" in sd else None,
        reg_tokens=reg, no_embed_class=reg > 0, class_token=True, num_classes=0,
        global_pool="token",
    )
    if glu:
        kw.update(mlp_layer=SwiGLUPacked, act_layer=nn.SiLU)
    return kw


def _check_input_size(input_size, patch: int = 14) -> tuple[int, int]:
    try:
        h, w = (int(input_size[0]), int(input_size[1]))
    except (TypeError, ValueError, IndexError):
        raise BackboneError(f"input_size: expected (H, W), got {input_size!r}") from None
    if h < patch or w < patch or h % patch or w % patch:
        raise BackboneError(f"input_size: H and W must be positive multiples of the patch size {patch}, got {(h, w)}")
    return h, w


@register_backbone("dinov2")
class DinoV2Backbone(Backbone):
    name = "dinov2"
    mean = IMAGENET_MEAN
    std = IMAGENET_STD

    def __init__(self, checkpoint: str | Path | None = None, device: str = "auto",
                 input_size=DEFAULT_INPUT_SIZE, batch_size: int = 4,
                 num_heads: int | None = None, dtype: str = "float32", shade_sigma: float | None = None):
        import torch
        from timm.layers import resample_abs_pos_embed
        from timm.models.vision_transformer import VisionTransformer

        if checkpoint is None:
            raise BackboneError(
                "features_checkpoint: the dinov2 backbone needs a local checkpoint file "
                "(dinov2_vitg14_reg4_pretrain.pth or a timm vit_giant_patch14_reg4_dinov2 state_dict)"
            )
        if dtype not in _DTYPES:
            raise BackboneError(f"dtype: must be one of {sorted(set(_DTYPES))}, got {dtype!r}")
        super().__init__(device=device, batch_size=batch_size, shade_sigma=shade_sigma)
        path = Path(checkpoint)
        sd, self.checkpoint_format = to_timm_state_dict(load_state_dict_file(path), path)
        arch = infer_architecture(sd, path, num_heads)
        self.patch_size = arch["patch_size"]
        self.dim = arch["embed_dim"]
        self._input_size = _check_input_size(input_size, self.patch_size)
        model = VisionTransformer(img_size=self._input_size, **arch)
        grid = tuple(model.patch_embed.grid_size)
        n_prefix = 0 if arch["no_embed_class"] else 1
        pos = sd["pos_embed"]
        if pos.shape[-1] != self.dim:
            raise BackboneError(f"features_checkpoint {path}: pos_embed width {pos.shape[-1]} != embed dim {self.dim}")
        n_tok = pos.shape[1] - n_prefix
        if n_tok != grid[0] * grid[1]:
            side = int(round(math.sqrt(n_tok)))
            if side * side != n_tok:
                raise BackboneError(
                    f"features_checkpoint {path}: pos_embed holds {n_tok} positions, not a square grid"
                )
            sd["pos_embed"] = resample_abs_pos_embed(
                pos, new_size=list(grid), old_size=[side, side], num_prefix_tokens=n_prefix,
                interpolation="bicubic", antialias=True,
            )
        try:
            model.load_state_dict(sd, strict=True)
        except RuntimeError as e:
            raise BackboneError(
                f"features_checkpoint {path}: does not fit the inferred ViT "
                f"(dim {self.dim}, depth {arch['depth']}): {str(e).splitlines()[0]}"
            ) from None
        self._dtype = getattr(torch, _DTYPES[dtype])
        model.eval().requires_grad_(False)
        self.model = model.to(self.device, dtype=self._dtype)
        self.checkpoint = str(path)
        self.architecture = {k: v for k, v in arch.items() if k not in ("mlp_layer", "act_layer")}
        self.architecture["swiglu"] = "mlp_layer" in arch

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        return self._input_size

    def _forward(self, x):
        m = self.model
        tokens = m.forward_features(x.to(self._dtype))  # (B, prefix + N, D), final LayerNorm applied
        patches = tokens[:, m.num_prefix_tokens:]
        gh, gw = m.patch_embed.grid_size
        return patches.reshape(x.shape[0], gh, gw, -1).permute(0, 3, 1, 2)
