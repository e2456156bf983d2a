"""A synthetic winter sequence: world + drive + sensors, rendered frame by frame.

``Synthesizer(scene, frames, seed, ...)`` builds the world and the drive; ``render(i)`` gives
frame i (image, scan, ground truth and what every pixel and point hit) and is deterministic
for (seed, i) whatever order frames are rendered in; ``write(out_dir)`` stores the sequence
in the native layout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from roadtrace.labeler.frame import Calibration, Frame, OriginPoints, PoseStream, Scan
from . import props
from .camera import BASE_W, CameraModel, CameraView, Look, render
from .lidar import LIDARS, MOUNT_HEIGHTS, LidarModel, LidarReturns, simulate_scan
from .poses import GNSS2LIDAR, LIDAR_HEIGHT, Drive, GnssModel, drive
from .world import SDGrid, SceneConfig, World

S_FIRST = 150.0  # m of road before the first frame (the lidar sees behind too)
CAMERA_RANGE = 320.0
LIDAR_REACH = 165.0


def sensor_models(lidar: str = "vlp32c", lidar_height: float | None = None, fov: float | None = None,
                  camera_z: float = -0.3, width: int = 1224, height: int = 400) -> tuple[LidarModel, CameraModel]:
    """The lidar and camera of ``roadtrace synth --lidar --lidar-height --fov --camera-z --width
    --height``: a beam layout of ``LIDARS`` at its mounting height (``MOUNT_HEIGHTS``, or
    ``lidar_height``), a camera of horizontal field of view ``fov`` degrees (30-120; None: f =
    640 px at 1224 wide, 87 degrees) at ``camera_z`` m relative to the lidar.  A bad value
    raises ValueError naming the argument."""
    if lidar not in LIDARS:
        raise ValueError(f"lidar: unknown beam layout {lidar!r} (known: {', '.join(LIDARS)})")
    if fov is not None and not 30.0 <= fov <= 120.0:
        raise ValueError(f"fov: must lie in [30, 120] degrees, got {fov}")
    focal = 640.0 if fov is None else (BASE_W / 2) / math.tan(math.radians(fov) / 2)  # px at BASE_W wide
    camera = CameraModel(width=width, height=height, focal=focal, position=(0.5, 0.0, float(camera_z)))
    return LidarModel(elevations=LIDARS[lidar],
                      height=MOUNT_HEIGHTS[lidar] if lidar_height is None else float(lidar_height)), camera


def calibration_errors(err) -> tuple[float, float, float]:
    """``calibration_error`` checked: (yaw, pitch, roll) degrees, each finite and within 5."""
    try:
        vals = tuple(float(x) for x in err)
    except (TypeError, ValueError):
        raise ValueError(f"calibration_error: expected (yaw, pitch, roll) degrees, got {err!r}") from None
    if len(vals) != 3 or not all(math.isfinite(v) and abs(v) <= 5.0 for v in vals):
        raise ValueError(f"calibration_error: expected 3 finite angles within 5 degrees, got {err!r}")
    return vals


def recorded_camera(camera: CameraModel, error: tuple[float, float, float]) -> CameraModel:
    """The camera mounting a recording states: ``camera`` turned by ``error`` (yaw left, pitch
    down, roll; degrees) about its own centre.  The images are rendered with ``camera``; the
    labeler reads this one's extrinsics (a lidar-camera calibration that is off)."""
    if not any(error):
        return camera
    import dataclasses

    dy, dp, dr = error
    return dataclasses.replace(camera, yaw=camera.yaw + dy, pitch=camera.pitch + dp, roll=camera.roll + dr)


@dataclass
class SimFrame:
    name: str
    image: np.ndarray  # (H, W, 3) uint8 RGB
    scan: Scan
    gt_mask: np.ndarray  # (H, W) bool
    pose_id: int
    lidar: LidarReturns  # the scan plus the class of every return
    view: CameraView  # the image plus the class and depth of every pixel
    T_world_lidar: np.ndarray  # (4, 4) true sensor pose


class Synthesizer:
    """Everything needed to render a sequence; cheap to build, frames rendered on demand."""

    def __init__(
        self,
        scene: str = "countryside",
        frames: int = 10,
        seed: int = 0,
        every: float = 10.0,
        width: int = 1224,
        height: int = 400,
        config: SceneConfig | None = None,
        lidar: LidarModel | None = None,
        camera: CameraModel | None = None,
        gnss: GnssModel | None = None,
        calibration_error: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):
        if frames < 1:
            raise ValueError(f"frames: must be >= 1, got {frames}")
        if not 0.5 <= every <= 100.0:
            raise ValueError(f"every: metres between frames must lie in [0.5, 100], got {every}")
        self.config = config or SceneConfig.for_scene(scene)
        self.seed = int(seed)
        self.n_frames = int(frames)
        self.every = float(every)
        self.lidar_model = lidar or LidarModel()
        self.camera_model = camera or CameraModel(width=width, height=height)
        self.gnss_model = gnss or GnssModel()
        length = S_FIRST + (frames - 1) * every + CAMERA_RANGE + 20.0
        self.world = World(self.config, length, self.seed, first_frame_s=S_FIRST)
        self.drive: Drive = drive(self.world, self.n_frames, self.every, self.seed, S_FIRST,
                                  lidar_height=self.lidar_model.height, gnss=self.gnss_model)
        self.look = Look.draw(np.random.default_rng([self.seed, 4]), self.config.weather)
        cam = self.camera_model
        self.calibration_error = calibration_errors(calibration_error)
        self.calib = Calibration(cam.K, np.zeros(5), recorded_camera(cam, self.calibration_error).extrinsics,
                                 GNSS2LIDAR.copy())

    # ------------------------------------------------------------------
    @property
    def poses(self) -> PoseStream:
        return self.drive.poses

    @property
    def frame_names(self) -> list[str]:
        return [f"{i:06d}" for i in range(self.n_frames)]

    def sensor_pose(self, i: int) -> np.ndarray:
        """World <- lidar 4x4 at frame i."""
        k = int(self.drive.frame_ids[i])
        T = np.eye(4)
        T[:3, :3] = self.drive.R_wl[k]
        T[:3, 3] = self.drive.lidar_pos[k]
        return T

    def to_lidar(self, i: int, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) in frame i's lidar frame."""
        T = self.sensor_pose(i)
        return (np.asarray(points_world, float) - T[:3, 3]) @ T[:3, :3]

    def path_ahead(self, i: int, length: float = 100.0) -> np.ndarray:
        """The true ground path of the vehicle's centre line from frame i on, in its lidar frame."""
        k = int(self.drive.frame_ids[i])
        g = self.drive.ground[k:]
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(g[:, :2], axis=0), axis=1))])
        return self.to_lidar(i, g[along <= length])

    def dynamic_objects(self, i: int):
        """Vehicles that move with traffic: one ahead in the ego lane, one oncoming (per frame)."""
        rng = np.random.default_rng([self.seed, 5, i])
        w, cfg = self.world, self.config
        k = int(self.drive.frame_ids[i])
        s_ego = float(self.drive.s[k])
        out = []
        lead = rng.random() < cfg.lead_vehicle_prob
        gap = rng.uniform(12.0, 45.0)
        kind = "van" if rng.random() < 0.4 else "car"
        color = props.CAR_COLORS[int(rng.integers(len(props.CAR_COLORS)))]
        if lead:
            s = s_ego + gap
            d = float(np.interp(s, w.st, w.lane_center_r)) + rng.uniform(-0.2, 0.2)
            p, h = w.place(s, d)
            out.extend(props.vehicle(kind, p, h + rng.uniform(-0.03, 0.03), color))
        onc = w.two_lane and rng.random() < cfg.oncoming_prob
        gap = rng.uniform(12.0, 90.0)
        kind = "van" if rng.random() < 0.3 else "car"
        color = props.CAR_COLORS[int(rng.integers(len(props.CAR_COLORS)))]
        parked = w.parked_on_road
        s = s_ego + gap
        if onc and not any(abs(s - q) < 9.0 for q in parked):
            if w.divided:
                d = float(np.interp(s, w.st, w.lane_center_l)) + rng.uniform(-0.2, 0.2)
            else:
                d = float(np.interp(s, w.st, w.half_smooth[0])) / 2 + rng.uniform(-0.2, 0.2)
            p, h = w.place(s, d)
            out.extend(props.vehicle(kind, p, h + np.pi + rng.uniform(-0.03, 0.03), color))
        return out

    def _grid(self, lidar_xy: np.ndarray, cam_xy: np.ndarray, yaw: float) -> SDGrid:
        ang = yaw + np.deg2rad(np.linspace(-55, 55, 12))
        far = cam_xy + CAMERA_RANGE * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        pts = np.vstack([far, cam_xy, lidar_xy - LIDAR_REACH, lidar_xy + LIDAR_REACH])
        lo, hi = pts.min(0), pts.max(0)
        return SDGrid.covering(self.world, lo[0], hi[0], lo[1], hi[1])

    def render(self, i: int) -> SimFrame:
        if not 0 <= i < self.n_frames:
            raise IndexError(f"frame index {i} out of range [0, {self.n_frames})")
        rng = np.random.default_rng([self.seed, 3, i])
        T = self.sensor_pose(i)
        R_wl, L = T[:3, :3], T[:3, 3]
        ext = self.camera_model.extrinsics  # the true mounting (self.calib: what is recorded)
        R_wc = R_wl @ ext[:3, :3].T
        C = L + R_wl @ np.asarray(self.camera_model.position)
        yaw = float(np.arctan2(R_wl[1, 0], R_wl[0, 0]))
        grid = self._grid(L[:2], C[:2], yaw)
        prims = self.world.objects_near(L[:2], CAMERA_RANGE + 20.0) + self.dynamic_objects(i)
        vib = rng.uniform(*self.config.vibration_deg) if rng.random() < self.config.vibration_prob else 0.0
        ret = simulate_scan(self.world, grid, prims, L, R_wl, self.lidar_model, rng,
                            vibration=vib, snowfall=self.look.weather == "snowfall", bias_seed=self.seed)
        view = render(self.world, grid, prims, R_wc, C, self.camera_model, self.look, rng, CAMERA_RANGE)
        k = int(self.drive.frame_ids[i])
        return SimFrame(self.frame_names[i], view.image, ret.scan, view.gt, k, ret, view, T)

    def frame(self, i: int, sim: SimFrame | None = None, config=None) -> Frame:
        """Frame i as the labeler sees it (poses from the frame's pose on)."""
        from roadtrace.labeler.config import from_mapping

        sim = sim or self.render(i)
        origin = OriginPoints.from_config(config or from_mapping(self.params))
        return Frame(sim.name, sim.image, sim.scan, self.poses[sim.pose_id:], self.calib, origin, sim.gt_mask)

    def write(self, out_dir: str | Path, name: str | None = None, progress=None) -> Path:
        """Render every frame into a native sequence directory ``out_dir``."""
        from roadtrace.labeler.layouts.native import SequenceWriter

        out_dir = Path(out_dir)
        name = name or f"{self.config.scene}-{self.seed}"
        with SequenceWriter(out_dir, name, self.calib, self.poses, self.lidar_model.n_rings,
                            params=self.params or None) as wr:
            for i in range(self.n_frames):
                f = self.render(i)
                wr.add(f.name, f.image, f.scan, f.pose_id, gt_mask=f.gt_mask)
                if progress is not None:
                    progress(i)
        return out_dir

    @property
    def params(self) -> dict:
        """Labeler parameters that belong to this recording: the wheel-contact points when the
        lidar is not mounted at the labeler's default 2.1 m (empty otherwise, so sequences at
        the default height stay byte-identical to earlier ones)."""
        h = float(self.lidar_model.height)
        if abs(h - LIDAR_HEIGHT) < 1e-9:
            return {}
        return {"center_scan_loc": [2.0, 0.0, -h], "l_wheel_scan_loc": [2.0, 1.0, -h],
                "r_wheel_scan_loc": [2.0, -1.0, -h]}

    def describe(self) -> dict:
        w = self.world
        return {
            "scene": self.config.scene, "seed": self.seed, "frames": self.n_frames, "every_m": self.every,
            "two_lane": w.two_lane, "surface": w.surface_kind, "weather": self.look.weather,
            "objects": len(w.objects), "poses": len(self.poses),
        }
