"""The autolabeler: Frame -> FrameLabels, every intermediate kept (method steps 1-13).

``Autolabeler`` carries the camera prototype from frame to frame (step 11), so frames of one
sequence go through it in order; ``reset()`` between sequences, ``warm_up(seq, i)`` before
starting in the middle of one (what a resumed or parallel run does).

Beyond the paper (both off by default, see the README): ``accumulate_frames`` > 0 completes
each frame's lidar label with the labels of the next frames (labeler.accumulate), which
``label(frame, future=[...])`` takes, or ``label_at(seq, i)`` loads from the sequence (the
runner's way: a chunk reads up to k frames past its end); ``second_segment`` restarts the
gradient label past a median barrier (labeler.segments).  The camera learns from the lidar
label as extended.
"""
from __future__ import annotations

import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Iterable, Sequence as _Seq

import numpy as np

from roadtrace.core.components import CAMERA, COMPONENTS, parse_components
from roadtrace.core.errors import ConfigError

from .accumulate import ScanLabel, accumulate_frame, scan_label
from .config import LabelerConfig
from .crf import binary_label
from .fusion import fuse_lidar_camera
from .geometry import project_points
from .lidar import LidarLabels, lidar_labels, occluded_trajectory, point_pixel_label, with_pixel_label
from .segments import apply_second_segment
from .widening import apply_width_continuity, pose_distance
from .trajectory import Trajectory, fit_trajectory

@dataclass
class FrameLabels:
    """The labels of one frame and what they were made from."""

    mask: np.ndarray  # (H, W) bool final road mask
    soft: np.ndarray  # (H, W) float32 fused label in [0, 1]
    lidar: np.ndarray | None  # (H, W) float32 pixel lidar label, NaN = unknown
    camera: np.ndarray | None  # (H, W) float32 camera label, NaN = unknown
    trajectory: Trajectory
    point_labels: LidarLabels | None
    prototype_source: str  # "current" | "memory" | "none" | "off"
    timings: dict = field(default_factory=dict)  # seconds per stage

    @property
    def n_trajectory_rings(self) -> int:
        return len(self.trajectory.ring)

    # what the overlays draw ----------------------------------------------------------
    @property
    def trajectory_polygon_uv(self) -> np.ndarray | None:
        return self._uv(self.trajectory.polygon)

    @property
    def wheel_uv(self) -> list[np.ndarray] | None:
        t = self.trajectory
        if t.empty:
            return None
        return [self._uv(np.vstack([t.origin_left, t.left])), self._uv(np.vstack([t.origin_right, t.right]))]

    @property
    def points_uv(self) -> np.ndarray | None:
        return self.trajectory.uv[self.trajectory.fov]

    @property
    def points_label(self) -> np.ndarray | None:
        if self.point_labels is None:
            return np.full(int(self.trajectory.fov.sum()), np.nan)
        return self.point_labels.lidar[self.trajectory.fov]

    def _uv(self, pts: np.ndarray) -> np.ndarray | None:
        if pts is None or len(pts) == 0:
            return None
        uv, _ = project_points(pts, self._K, self._ext)
        return uv

    _K: np.ndarray = field(default=None, repr=False)
    _ext: np.ndarray = field(default=None, repr=False)


# The road's width over the drive: at most this many earlier sweeps are kept (a car standing
# still keeps adding the same stretch), and they are let go a little past width_history m (a
# sweep at the limit may still be in reach of the next frame).
WIDTH_HISTORY_FRAMES = 200
WIDTH_HISTORY_SLACK_M = 5.0


class Autolabeler:
    """Label frames of a sequence in order.

    ``components``: the cues fused (paper: all three). ``crf``: refine with the dense CRF
    (else l > 0.5). ``backbone``: a ready camera backbone to share (default: built from
    ``config.features`` on first use).
    """

    def __init__(self, config: LabelerConfig | None = None, components: Iterable[str] = COMPONENTS,
                 crf: bool = True, backbone=None):
        self.config = config or LabelerConfig()
        self.components = parse_components(components)
        self.lidar_components = tuple(c for c in self.components if c != CAMERA)
        self.crf = bool(crf)
        self.camera = None
        self._cues: OrderedDict = OrderedDict()  # frame key -> (traj, ll, ScanLabel)
        self._frames: OrderedDict = OrderedDict()  # (id(seq), i) -> Frame, for label_at
        # the road's width over the drive: the WidthRecords of the frames labelled before
        self._width_past: deque = deque(maxlen=WIDTH_HISTORY_FRAMES)
        self._width_records: OrderedDict = OrderedDict()  # frame key -> its WidthRecord
        if CAMERA in self.components:
            from .camera.label import CameraLabeler

            # scoring etc. from the config; the lidar cues it learns from, for the rules that
            # depend on them (camera_gradient_negative_margin)
            self.camera = CameraLabeler(backbone, self.config, teacher=self.lidar_components)

    # ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the camera prototype: a new sequence starts."""
        self._cues.clear()
        self._frames.clear()
        self._width_past.clear()
        self._width_records.clear()
        if self.camera is not None:
            self.camera.reset()

    @property
    def _width_over_drive(self) -> bool:
        return bool(self.config.width_continuity and self.config.width_history and self.lidar_components)

    def _remember_width(self, frame) -> None:
        """Frame ``frame`` is labelled: its sweep's edges join the history of the next frames
        (those farther than width_history m from it are let go)."""
        if self._width_over_drive:
            rec = self._width_records.pop(self._key(frame), None)
            if rec is not None:
                self._width_past.append(rec)
                far = self.config.width_history + WIDTH_HISTORY_SLACK_M
                d = pose_distance(np.stack([r.pose for r in self._width_past]), rec.pose)
                for _ in range(int(np.argmax(d <= far))):  # the oldest, up to the first within reach
                    self._width_past.popleft()

    def _width_history_at(self, pose) -> tuple:
        """The remembered sweeps whose pose lies within width_history m of ``pose``."""
        if not (self._width_over_drive and self._width_past):
            return ()
        d = pose_distance(np.stack([r.pose for r in self._width_past]), pose)  # one UTM conversion
        return tuple(r for r, x in zip(self._width_past, d) if x <= self.config.width_history)

    def warm_up(self, seq, index: int, max_back: int = 50) -> bool:
        """Load the prototype memory a sequential run would have had before frame ``index``.

        Walks back from ``index - 1`` to the nearest frame with enough trajectory patches and
        takes its prototype.  Returns whether one was found.  With ``width_history`` the edges
        of the frames before ``index`` within reach are loaded too (each frame's own: what a
        sequential run holds; the camera's warm-up frames see those before them).
        """
        records: dict = {}  # j -> WidthRecord of the frames before index within reach
        if self._width_over_drive and index > 0:
            here = seq[index]
            here = np.array([here.poses.lat[0], here.poses.lon[0], 0.0])
            reach = self.config.width_history + WIDTH_HISTORY_SLACK_M
            for j in range(index - 1, max(-1, index - 1 - WIDTH_HISTORY_FRAMES), -1):
                frame = seq[j]
                if pose_distance([frame.poses.lat[0], frame.poses.lon[0]], here) > reach:
                    break
                self._lidar(frame, fit_trajectory(frame, self.config))
                rec = self._width_records.pop(self._key(frame), None)
                if rec is not None:
                    records[j] = rec

        def history_before(j: int) -> None:  # what a sequential run held before frame j
            self._width_past.clear()
            self._width_past.extend(records[k] for k in sorted(records) if k < j)

        found = False
        if self.camera is not None and index > 0:
            found = self._warm_up_camera(seq, index, max_back, history_before if records else None)
        if records:
            history_before(index)
        return found

    def _warm_up_camera(self, seq, index: int, max_back: int, history_before) -> bool:
        """The camera as a sequential run left it before ``index``: the last frame it was
        fitted on, and the ``camera_memory`` such frames before that one (replayed in order),
        found within ``max_back`` frames."""
        cam = self.camera
        want = 1 + (cam.config.camera_memory if cam.scoring == "discriminant" else 0)
        found = []  # latest first: (frame, trajectory, lidar cues, lidar label, hidden)
        for j in range(index - 1, max(-1, index - 1 - max_back), -1):
            frame = seq[j]
            traj = fit_trajectory(frame, self.config)
            if traj.empty:
                continue
            if history_before is not None:
                history_before(j)
            grid = cam.backbone.grid_shape(frame.height, frame.width)
            future = self.future_frames(seq, j) or None
            ll = self._lidar(frame, traj) if self._camera_learns_lidar else None
            lidar = self._camera_lidar(frame, traj, ll, future)
            hidden = self._hidden_trajectory(frame, traj)
            if cam.enough_reference(traj.mask, grid, lidar, hidden):
                found.append((frame, traj, ll, lidar, hidden))
                if len(found) == want:
                    break
        for frame, traj, ll, lidar, hidden in reversed(found):
            feats = cam.backbone.features(frame.image[None])[0]
            height = self._height_pixel(frame, traj, ll, lidar)
            cam.label_from_features(feats, traj.mask, (frame.height, frame.width), lidar=lidar,
                                    height=height, hidden=hidden)
        return bool(found)

    @property
    def _camera_learns_lidar(self) -> bool:
        """Whether the camera learns from the fused lidar cues (not the camera alone)."""
        return self.camera is not None and self.camera.needs_lidar and bool(self.lidar_components)

    def _camera_lidar(self, frame, traj: Trajectory, ll: LidarLabels | None,
                      future=None) -> np.ndarray | None:
        """The lidar pixel label the camera learns from: the label of the lidar cues that are
        fused (H+G by default, extended as configured), None for the camera alone, so no cue
        enters that was not asked for; reuses ``ll`` when given."""
        if not self._camera_learns_lidar:
            return None
        if ll is None:
            ll = self._lidar(frame, traj)
        return self._extended(frame, traj, ll, future)

    def _hidden_trajectory(self, frame, traj: Trajectory) -> np.ndarray | None:
        """The trajectory's pixels an upright obstacle hides (a car ahead in the lane), which
        the camera does not learn as the driven surface, when ``lidar_obstacle_height`` is set
        (:func:`~roadtrace.labeler.lidar.occluded_trajectory`); else None."""
        if self.config.lidar_obstacle_height is None:
            return None
        return occluded_trajectory(frame, traj, self.config)

    def _height_pixel(self, frame, traj: Trajectory, ll: LidarLabels | None, lidar) -> np.ndarray | None:
        """The pixel label of the height cue alone, for ``camera_height_positives``: only when
        it is on, the camera learns from a lidar label and that label fuses the height cue
        with another (with H alone the lidar label is that label already)."""
        if (self.config.camera_height_positives is None or lidar is None or ll is None
                or "height" not in self.lidar_components or len(self.lidar_components) < 2):
            return None
        return point_pixel_label(traj, ll.height, frame.scan.ring, (frame.height, frame.width),
                                 frame.calib.K, frame.calib.extrinsics)

    # beyond the paper ------------------------------------------------------------------
    @property
    def accumulating(self) -> bool:
        return self.config.accumulate_frames > 0 and bool(self.lidar_components)

    def _lidar(self, frame, traj: Trajectory) -> LidarLabels:
        cfg = self.config
        rules = cfg.second_segment or cfg.width_continuity  # they change point labels first
        ll = lidar_labels(frame, traj, cfg, components=self.lidar_components, pixel=not rules)
        if cfg.second_segment:
            ll = apply_second_segment(frame, traj, ll, cfg, pixel=False)
        if cfg.width_continuity:
            info: dict = {}
            ll = apply_width_continuity(frame, traj, ll, cfg, pixel=False,
                                        history=self._width_history_at(traj.pose),
                                        info=info)
            if self._width_over_drive and "record" in info:
                self._width_records[self._key(frame)] = info["record"]
                while len(self._width_records) > cfg.accumulate_frames + 4:
                    self._width_records.popitem(last=False)
        return with_pixel_label(ll, frame, traj, cfg=cfg) if rules else ll

    @staticmethod
    def _key(frame) -> tuple:
        p = frame.scan.points
        return (frame.name, float(frame.poses.lat[0]), float(frame.poses.lon[0]),
                float(frame.poses.azimuth[0]), len(p), float(p.sum()) if len(p) else 0.0)

    def _cue(self, frame, traj: Trajectory | None = None):
        """(traj, ll, ScanLabel) of a frame, cached while accumulating (a frame is a future
        of the k frames before it, then labelled itself)."""
        key = self._key(frame)
        hit = self._cues.get(key)
        if hit is None:
            traj = traj if traj is not None else fit_trajectory(frame, self.config)
            ll = self._lidar(frame, traj)
            hit = (traj, ll, scan_label(frame, traj, ll.lidar, self.config.accumulate_max_gap))
            self._cues[key] = hit
            while len(self._cues) > self.config.accumulate_frames + 2:
                self._cues.popitem(last=False)
        return hit

    def _extended(self, frame, traj: Trajectory, ll: LidarLabels, future) -> np.ndarray:
        """The lidar pixel label, completed by the future frames' when accumulating."""
        if not self.accumulating or not future:
            return ll.pixel
        k = self.config.accumulate_frames
        records: list[ScanLabel] = [f if isinstance(f, ScanLabel) else self._cue(f)[2] for f in list(future)[:k]]
        t0 = time.perf_counter()  # the futures' own steps 1-10 above are theirs, done early
        out = accumulate_frame(frame, traj, ll.pixel, records, self.config)
        self._accumulate_s = time.perf_counter() - t0
        return out

    def future_frames(self, seq, i: int) -> list:
        """The frames after ``i`` that accumulation reads (none when not accumulating)."""
        if not self.accumulating:
            return []
        return [self._load(seq, j) for j in range(i + 1, min(len(seq), i + 1 + self.config.accumulate_frames))]

    def _load(self, seq, i: int):
        key = (id(seq), i)
        f = self._frames.get(key)
        if f is None:
            f = self._frames[key] = seq[i]
            while len(self._frames) > self.config.accumulate_frames + 2:
                self._frames.popitem(last=False)
        return f

    def frame_at(self, seq, i: int):
        """Frame ``i`` of ``seq`` (kept while accumulating, as a future of earlier frames)."""
        return self._load(seq, i) if self.accumulating else seq[i]

    def label_at(self, seq, i: int, frame=None) -> FrameLabels:
        """The labels of frame ``i`` of ``seq`` (``frame``: that frame, if already loaded),
        with the frames after it as the future when accumulating (each loaded once and kept
        while it is needed)."""
        frame = self.frame_at(seq, i) if frame is None else frame
        if not self.accumulating:
            return self.label(frame)
        return self.label(frame, future=self.future_frames(seq, i))

    # ---------------------------------------------------------------------------------
    def label(self, frame, future: _Seq | None = None) -> FrameLabels:
        """One frame; ``future``: the frames after it (Frame or ScanLabel), used when
        ``accumulate_frames`` > 0 (at most that many, the nearest first)."""
        return self.label_batch([frame], None if future is None else [future])[0]

    def label_batch(self, frames: _Seq, futures: _Seq | None = None, features=None) -> list[FrameLabels]:
        """Frames of one sequence, in order; the backbone sees them as one batch.

        ``futures``: per frame, its future frames (see :meth:`label`).  ``features``: this
        batch's backbone features when the caller already has them from the same backbone
        (the ablation shares one pass between its rows); else computed."""
        frames = list(frames)
        if not frames:
            return []
        futures = list(futures) if futures is not None else [None] * len(frames)
        if len(futures) != len(frames):
            raise ConfigError("futures", f"{len(futures)} lists for {len(frames)} frames")
        timings = [dict() for _ in frames]
        trajs = []
        for f, t in zip(frames, timings):
            t0 = time.perf_counter()
            trajs.append(self._cue(f)[0] if self.accumulating else fit_trajectory(f, self.config))
            t["trajectory"] = time.perf_counter() - t0
        feats = None
        if self.camera is not None and features is not None:
            if len(features) != len(frames):
                raise ValueError(f"features: {len(features)} for {len(frames)} frames")
            feats = features
        elif self.camera is not None:
            t0 = time.perf_counter()
            shapes = {f.image.shape for f in frames}
            if len(shapes) == 1:
                feats = self.camera.backbone.features(np.stack([f.image for f in frames]))
            else:  # mixed sizes: one at a time
                feats = [self.camera.backbone.features(f.image[None])[0] for f in frames]
            dt = (time.perf_counter() - t0) / len(frames)
            for t in timings:
                t["backbone"] = dt
        out = []
        for k, (frame, traj, t) in enumerate(zip(frames, trajs, timings)):
            out.append(self._finish(frame, traj, None if feats is None else feats[k], t, futures[k]))
        return out

    def _finish(self, frame, traj: Trajectory, feats, t: dict, future=None) -> FrameLabels:
        cfg = self.config
        t0 = time.perf_counter()
        ll = None
        l_lidar = None
        if self.lidar_components:
            ll = self._cue(frame, traj)[1] if self.accumulating else self._lidar(frame, traj)
            self._remember_width(frame)
            t["lidar"] = time.perf_counter() - t0
            self._accumulate_s = 0.0
            l_lidar = self._extended(frame, traj, ll, future)
            if self.accumulating:
                t["accumulate"] = self._accumulate_s
        else:
            t["lidar"] = time.perf_counter() - t0
        l_cam, source = None, "off"
        if self.camera is not None:
            t0 = time.perf_counter()
            lidar = l_lidar if self._camera_learns_lidar else None
            height = self._height_pixel(frame, traj, ll, lidar)
            cl = self.camera.label_from_features(feats, traj.mask, (frame.height, frame.width),
                                                 lidar=lidar, height=height,
                                                 hidden=self._hidden_trajectory(frame, traj))
            l_cam, source = cl.label, cl.source
            t["camera"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        soft = fuse_lidar_camera(l_lidar, l_cam, unknown=0.0, mode=cfg.fusion_mode,
                                 lidar_weight=cfg.fusion_lidar_weight)
        t["fusion"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mask = binary_label(frame.image, soft, cfg, crf=self.crf)
        t["crf" if self.crf else "threshold"] = time.perf_counter() - t0
        return FrameLabels(mask=mask, soft=soft, lidar=l_lidar, camera=l_cam, trajectory=traj,
                           point_labels=ll, prototype_source=source, timings=t,
                           _K=frame.calib.K, _ext=frame.calib.extrinsics)
