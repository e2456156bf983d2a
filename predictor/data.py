"""Training data: (image, autolabel) pairs from ``roadtrace autolabel`` output directories.

Each autolabel DIR holds ``manifest.json`` (``{"source": {"path", "seq"}, "frames": [...],
"params": {...}}``) and ``labels/<frame>.png`` (0/255).  Images, and ground truth where the
source has it, are read from the source through ``labeler.layouts.open_sequence``, with the
crop the labels were made with (``params.crop_start`` / ``crop_end`` of the manifest).

Validation is split **by sequence**: whole autolabel DIRs are held out (``--val-data``, or
the last ``--data`` DIR).  With a single DIR the frames are split into two contiguous
blocks, the last ``val_fraction`` of the frames for validation, with ``val_gap`` frames
dropped between the blocks so that neighbouring, near-identical frames never sit on both
sides.  Frames are never split at random.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch.utils.data import Dataset

from roadtrace.labeler.layouts import LayoutError, open_sequence
from roadtrace.core.atomic import read_mask, read_png

from .augment import Augmenter
from .imageops import resize_image, resize_mask, resize_soft


class DataError(ValueError):
    """An autolabel directory or its source cannot be used; the message names it."""


@dataclass(frozen=True)
class AutolabelDir:
    dir: Path
    source_path: str
    seq: str | None
    frames: tuple[str, ...]
    overrides: Mapping[str, Any] = field(default_factory=dict)  # the crop the labels used

    @property
    def name(self) -> str:
        return self.seq or self.dir.name

    def label_path(self, frame: str) -> Path:
        return self.dir / "labels" / f"{frame}.png"

    def soft_path(self, frame: str) -> Path:
        """The fused soft label (0..255) ``roadtrace autolabel`` writes next to the label."""
        return self.dir / "soft" / f"{frame}.png"

    def trained_on(self, frames: int | None = None) -> dict[str, Any]:
        return {
            "dir": str(self.dir),
            "source": self.source_path,
            "seq": self.seq,
            "frames": len(self.frames) if frames is None else int(frames),
        }

    def open(self):
        try:
            return open_sequence(self.source_path, self.seq, self.overrides or None)
        except (LayoutError, ValueError, OSError) as e:
            raise DataError(f"autolabel dir {self.dir}: cannot open its source {self.source_path}: {e}") from None


def read_autolabel_dir(path: str | Path) -> AutolabelDir:
    """Read and check an autolabel output directory (manifest + one label per frame)."""
    d = Path(path).resolve()
    mp = d / "manifest.json"
    if not mp.is_file():
        raise DataError(f"autolabel dir {d}: no manifest.json (is it a `roadtrace autolabel` output?)")
    try:
        manifest = json.loads(mp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{mp}: not valid JSON ({e})") from None
    src = manifest.get("source") if isinstance(manifest, dict) else None
    if not isinstance(src, dict) or not isinstance(src.get("path"), str):
        raise DataError(f"{mp}: 'source' must be {{'path': str, 'seq': str | null}}")
    seq = src.get("seq")
    if seq is not None and not isinstance(seq, str):
        raise DataError(f"{mp}: source.seq must be a string or null, got {seq!r}")
    raw = manifest.get("frames")
    if not isinstance(raw, list):
        raise DataError(f"{mp}: 'frames' must be a list of frame names")
    frames = tuple(str(f["name"]) if isinstance(f, dict) else str(f) for f in raw)
    if not frames:
        raise DataError(f"{mp}: lists no frames")
    missing = [f for f in frames if not (d / "labels" / f"{f}.png").is_file()]
    if missing:
        raise DataError(f"autolabel dir {d}: {len(missing)} labels missing, e.g. labels/{missing[0]}.png")
    source = Path(src["path"])
    if not source.is_absolute():
        source = (d / source).resolve()
    params = manifest.get("params") if isinstance(manifest.get("params"), dict) else {}
    overrides = {k: params[k] for k in ("crop_start", "crop_end") if k in params}
    return AutolabelDir(d, str(source), seq, frames, overrides)


Part = tuple[AutolabelDir, tuple[str, ...]]  # a directory and the frames of it in use


@dataclass(frozen=True)
class Split:
    train: list[Part]
    val: list[Part]
    description: str


def split_train_val(
    data: list[AutolabelDir], val_data: list[AutolabelDir], val_fraction: float, val_gap: int
) -> Split:
    """Hold out whole sequences; a single DIR is split in two contiguous blocks with a gap."""
    if val_data:
        return Split(
            [(d, d.frames) for d in data], [(d, d.frames) for d in val_data],
            f"validation by sequence: {', '.join(d.name for d in val_data)} (--val-data)",
        )
    if len(data) > 1:
        return Split(
            [(d, d.frames) for d in data[:-1]], [(data[-1], data[-1].frames)],
            f"validation by sequence: {data[-1].name} (the last --data DIR held out)",
        )
    d = data[0]
    n = len(d.frames)
    n_val = max(1, int(round(n * val_fraction)))
    n_train = n - n_val - val_gap
    if n_train < 2:
        raise DataError(
            f"autolabel dir {d.dir}: {n} frames are too few to split into train + {val_gap}-frame "
            f"gap + {n_val} validation frames; pass --val-data or more data"
        )
    return Split(
        [(d, d.frames[:n_train])], [(d, d.frames[n - n_val:])],
        f"single sequence {d.name}: frames 0..{n_train - 1} train, {n_train}..{n - n_val - 1} "
        f"dropped (gap), {n - n_val}..{n - 1} validation (contiguous blocks, not random frames)",
    )


class RoadDataset(Dataset):
    """Samples of ``parts`` resized to (height, width); optionally augmented.

    Item: ``{"image": float32 (3, H, W) in [0, 1], "label": float32 (H, W) autolabel {0, 1},
    "gt": uint8 (H, W) ground truth (zeros where absent), "has_gt": bool}``; with ``soft``
    also ``"soft": float32 (H, W)``, the fused soft label in [0, 1] (``soft/<frame>.png``).
    """

    def __init__(self, parts: list[Part], height: int, width: int, augmenter: Augmenter | None = None,
                 seed: int = 0, soft: bool = False):
        self.parts = list(parts)
        self.height, self.width = int(height), int(width)
        self.augmenter = augmenter
        self.seed = int(seed)
        self.soft = bool(soft)
        self.items = [(p, f) for p, (_, frames) in enumerate(self.parts) for f in frames]
        self._seqs: dict[int, Any] = {}
        self._index: dict[int, dict[str, int]] = {}
        self._rng: np.random.Generator | None = None
        self._rng_key: int | None = None

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self):  # open sequences are per process
        state = dict(self.__dict__)
        state.update(_seqs={}, _index={}, _rng=None, _rng_key=None)
        return state

    def _sequence(self, p: int):
        if p not in self._seqs:
            seq = self.parts[p][0].open()
            self._seqs[p] = seq
            self._index[p] = {n: i for i, n in enumerate(seq.frame_names)}
        return self._seqs[p], self._index[p]

    def _generator(self) -> np.random.Generator:
        info = torch.utils.data.get_worker_info()
        key = info.seed if info is not None else self.seed
        if self._rng is None or self._rng_key != key:
            self._rng = np.random.default_rng(key % (2**63))
            self._rng_key = key
        return self._rng

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Image, autolabel (bool) and ground truth (bool | None) at the source resolution."""
        p, name = self.items[i]
        d = self.parts[p][0]
        seq, index = self._sequence(p)
        if name not in index:
            raise DataError(f"autolabel dir {d.dir}: frame {name} is not in its source {d.source_path}")
        try:
            image, gt = seq.image_and_gt(index[name])  # no scan needed for training
            label = read_mask(d.label_path(name), what=f"label {name}")
        except (LayoutError, ValueError, OSError) as e:
            raise DataError(f"autolabel dir {d.dir}: frame {name}: {e}") from None
        if label.shape != image.shape[:2]:
            raise DataError(
                f"autolabel dir {d.dir}: label {name} is {label.shape}, its image {image.shape[:2]} "
                "(labels made with another crop?)"
            )
        return image, label, gt

    def load_soft(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """The fused soft label (uint8 0..255) of item ``i`` at the source resolution."""
        p, name = self.items[i]
        d = self.parts[p][0]
        path = d.soft_path(name)
        if not path.is_file():
            raise DataError(f"autolabel dir {d.dir}: soft/{name}.png missing (the soft-label loss "
                            "options need the fused soft labels `roadtrace autolabel` writes)")
        try:
            soft = read_png(path, rgb=False, what=f"soft label {name}")
        except (ValueError, OSError) as e:
            raise DataError(f"autolabel dir {d.dir}: frame {name}: {e}") from None
        if soft.ndim != 2 or soft.shape != shape:
            raise DataError(f"autolabel dir {d.dir}: soft label {name} is {soft.shape}, its image {shape}")
        return soft

    def __getitem__(self, i: int) -> dict[str, Any]:
        image, label, gt = self.load(i)
        soft = self.load_soft(i, image.shape[:2]) if self.soft else None
        image = resize_image(image, self.height, self.width)
        masks = [resize_mask(label, self.height, self.width)]
        if gt is not None:
            masks.append(resize_mask(gt, self.height, self.width))
        if soft is not None:  # last: nearest-neighbour geometry keeps its grey levels
            masks.append(resize_soft(soft, self.height, self.width))
        if self.augmenter is not None:
            image, masks = self.augmenter(image, masks, self._generator())
        gt_out = masks[1] if gt is not None else np.zeros((self.height, self.width), np.uint8)
        item = {
            "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0),
            "label": torch.from_numpy(masks[0].astype(np.float32)),
            "gt": torch.from_numpy(gt_out.astype(np.uint8)),
            "has_gt": gt is not None,
        }
        if soft is not None:
            item["soft"] = torch.from_numpy(masks[-1].astype(np.float32) / 255.0)
        return item
