"""The shared data model: one frame as every stage sees it.

Conventions (see ``docs`` in the README):

* Lidar frame: x forward, y left, z up, metres, origin at the lidar.
* ``Scan`` stores every point of a scan in one flat ``(N, 3)`` float64 array with a
  parallel ``ring`` index array (ring 0 = lowest beam).  Points of a ring may come in
  any azimuth order.  The flat form is what the vectorized labeler works on; ``rings()``
  gives the per-ring view of the published layout.
* Images are ``(H, W, 3)`` uint8 **RGB** in memory (readers convert from BGR files).
* ``Calibration.K`` is the camera matrix *of the image held by the frame* (any crop has
  already been applied to cy).
* ``PoseStream`` holds GNSS/INS samples (latitude, longitude in degrees, azimuth in degrees
  clockwise from north).  ``Frame.poses`` starts at the frame's own pose sample.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence as _Seq

import numpy as np


from roadtrace.core.errors import FrameError  # noqa: F401  (defined once, in core; .field names the part)


def _as_array(name: str, value, shape_tail: tuple[int, ...] | None, dtype) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if shape_tail is not None:
        if arr.ndim != len(shape_tail) or any(
            want is not None and got != want for got, want in zip(arr.shape, shape_tail)
        ):
            raise FrameError(f"{name}: expected shape {shape_tail}, got {arr.shape}")
    return arr


@dataclass(frozen=True)
class Scan:
    """A lidar scan as rings, stored flat.

    points: (N, 3) float64 x, y, z in the lidar frame.
    ring:   (N,) int32, ring index of each point, 0 = lowest beam.
    n_rings: number of rings the sensor has (rings may be empty).
    """

    points: np.ndarray
    ring: np.ndarray
    n_rings: int

    def __post_init__(self):
        pts = _as_array("scan.points", self.points, (None, 3), np.float64)
        ring = _as_array("scan.ring", self.ring, (None,), np.int32)
        if len(pts) != len(ring):
            raise FrameError(
                f"scan.ring: length {len(ring)} differs from scan.points length {len(pts)}"
            )
        if len(ring) and (ring.min() < 0 or ring.max() >= self.n_rings):
            raise FrameError(f"scan.ring: indices must lie in [0, {self.n_rings})")
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "ring", ring)
        object.__setattr__(self, "n_rings", int(self.n_rings))

    @classmethod
    def from_rings(cls, rings: _Seq[np.ndarray]) -> "Scan":
        """Build from a list of (n_i, 3) arrays, ring 0 first."""
        arrs = []
        for i, r in enumerate(rings):
            a = np.asarray(r, dtype=np.float64)
            if a.size == 0:
                a = a.reshape(0, 3)
            if a.ndim != 2 or a.shape[1] < 3:
                raise FrameError(f"scan ring {i}: expected (n, 3) points, got {a.shape}")
            arrs.append(a[:, :3])
        if not arrs:
            return cls(np.zeros((0, 3)), np.zeros(0, np.int32), 0)
        ring = np.concatenate([np.full(len(a), i, np.int32) for i, a in enumerate(arrs)])
        return cls(np.concatenate(arrs, axis=0), ring, len(arrs))

    def rings(self) -> list[np.ndarray]:
        """Per-ring view: list of (n_i, 3) arrays (copies), ring 0 first."""
        order = np.argsort(self.ring, kind="stable")
        counts = np.bincount(self.ring, minlength=self.n_rings)
        return np.split(self.points[order], np.cumsum(counts)[:-1])

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class PoseStream:
    """GNSS/INS samples: lat, lon (degrees), azimuth (degrees clockwise from north)."""

    lat: np.ndarray
    lon: np.ndarray
    azimuth: np.ndarray

    def __post_init__(self):
        lat = _as_array("poses.lat", self.lat, (None,), np.float64)
        lon = _as_array("poses.lon", self.lon, (None,), np.float64)
        az = _as_array("poses.azimuth", self.azimuth, (None,), np.float64)
        if not (len(lat) == len(lon) == len(az)):
            raise FrameError(
                f"poses: lat/lon/azimuth lengths differ ({len(lat)}, {len(lon)}, {len(az)})"
            )
        for name, a in (("poses.lat", lat), ("poses.lon", lon), ("poses.azimuth", az)):
            if not np.all(np.isfinite(a)):
                raise FrameError(f"{name}: contains NaN or infinite values")
        if len(lat) and (np.abs(lat).max() > 84 or np.abs(lon).max() > 180):
            raise FrameError("poses.lat/lon: outside the range UTM covers (|lat| <= 84)")
        object.__setattr__(self, "lat", lat)
        object.__setattr__(self, "lon", lon)
        object.__setattr__(self, "azimuth", az)

    @classmethod
    def from_array(cls, arr: np.ndarray) -> "PoseStream":
        arr = np.asarray(arr, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise FrameError(f"poses: expected (M, 3) lat, lon, azimuth, got {arr.shape}")
        return cls(arr[:, 0], arr[:, 1], arr[:, 2])

    def as_array(self) -> np.ndarray:
        return np.stack([self.lat, self.lon, self.azimuth], axis=1)

    def __len__(self) -> int:
        return len(self.lat)

    def __getitem__(self, sl: slice) -> "PoseStream":
        if not isinstance(sl, slice):
            raise TypeError("PoseStream supports slicing only")
        return PoseStream(self.lat[sl], self.lon[sl], self.azimuth[sl])


@dataclass(frozen=True)
class Calibration:
    """K (3x3) of the frame's image, distortion (5,), lidar->camera (4x4), gnss2lidar (4x4).

    Only the planar part of gnss2lidar is used (rows/cols x, y and the translation).
    Distortion coefficients are carried but, as in the authors' implementation, images are
    treated as undistorted.
    """

    K: np.ndarray
    dist: np.ndarray
    extrinsics: np.ndarray
    gnss2lidar: np.ndarray

    def __post_init__(self):
        K = _as_array("calibration.camera_matrix", self.K, (3, 3), np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        ext = _as_array("calibration.extrinsics", self.extrinsics, (4, 4), np.float64)
        g2l = _as_array("calibration.gnss2lidar", self.gnss2lidar, (4, 4), np.float64)
        for name, a in (
            ("calibration.camera_matrix", K),
            ("calibration.dist_coeffs", dist),
            ("calibration.extrinsics", ext),
            ("calibration.gnss2lidar", g2l),
        ):
            if not np.all(np.isfinite(a)):
                raise FrameError(f"{name}: contains NaN or infinite values")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise FrameError("calibration.camera_matrix: focal lengths must be positive")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "extrinsics", ext)
        object.__setattr__(self, "gnss2lidar", g2l)

    def cropped(self, crop_start: int) -> "Calibration":
        """The calibration of an image whose first ``crop_start`` rows were removed."""
        K = self.K.copy()
        K[1, 2] -= float(crop_start)
        return Calibration(K, self.dist, self.extrinsics, self.gnss2lidar)

    def resized(self, sx: float, sy: float) -> "Calibration":
        """The calibration of the image scaled by (sx, sy) (pixel-centre convention)."""
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Calibration(K, self.dist, self.extrinsics, self.gnss2lidar)


@dataclass(frozen=True)
class OriginPoints:
    """Vehicle origin points in the lidar frame: front-axle centre and front wheels on ground."""

    center: np.ndarray
    left_wheel: np.ndarray
    right_wheel: np.ndarray

    def __post_init__(self):
        for name in ("center", "left_wheel", "right_wheel"):
            a = _as_array(f"origin.{name}", getattr(self, name), (3,), np.float64)
            if not np.all(np.isfinite(a)):
                raise FrameError(f"origin.{name}: contains NaN or infinite values")
            object.__setattr__(self, name, a)

    @classmethod
    def from_config(cls, cfg) -> "OriginPoints":
        return cls(
            np.asarray(cfg.center_scan_loc, float),
            np.asarray(cfg.l_wheel_scan_loc, float),
            np.asarray(cfg.r_wheel_scan_loc, float),
        )


@dataclass(frozen=True)
class Frame:
    """Everything one frame carries through the pipeline."""

    name: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    scan: Scan
    poses: PoseStream  # from this frame's pose sample onward
    calib: Calibration
    origin: OriginPoints
    gt_mask: np.ndarray | None = None  # (H, W) bool, True = road

    def __post_init__(self):
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise FrameError(
                f"frame {self.name}: image must be (H, W, 3) uint8, got {img.shape} {img.dtype}"
            )
        if self.gt_mask is not None:
            gt = np.asarray(self.gt_mask).astype(bool)
            if gt.shape != img.shape[:2]:
                raise FrameError(
                    f"frame {self.name}: gt_mask shape {gt.shape} differs from image {img.shape[:2]}"
                )
            object.__setattr__(self, "gt_mask", gt)
        object.__setattr__(self, "image", img)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass
class Sequence:
    """A lazily loaded sequence of frames.

    ``loader(i)`` builds frame i on demand, so a sequence of thousands of frames costs
    nothing until it is iterated.
    """

    name: str
    frame_names: list[str]
    loader: Callable[[int], Frame] = field(repr=False)
    config: "object | None" = None  # the effective LabelerConfig of this sequence
    # Optional fast path: (image, gt_mask | None) of frame i without reading its scan.
    image_loader: "Callable[[int], tuple[np.ndarray, np.ndarray | None]] | None" = field(
        default=None, repr=False)
    # What the reader found worth reporting about the recording (e.g. frames whose sensor
    # timestamps disagree); `roadtrace info` prints it and the manifest keeps it.
    checks: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frame_names)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sequence {self.name}: frame index {i} out of range")
        return self.loader(i % len(self))

    def image_and_gt(self, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Frame i's RGB image and ground truth (None if absent), without its scan when the
        layout can: what training and evaluation need."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"sequence {self.name}: frame index {i} out of range")
        if self.image_loader is not None:
            return self.image_loader(i % len(self))
        f = self.loader(i % len(self))
        return f.image, f.gt_mask

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.loader(i)

    def index_of(self, frame_name: str) -> int:
        try:
            return self.frame_names.index(frame_name)
        except ValueError:
            raise KeyError(f"sequence {self.name}: no frame named {frame_name!r}") from None
