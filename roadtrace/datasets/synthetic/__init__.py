"""The synthetic winter world: countryside and suburb scenes with lidar, camera, GNSS/INS and
ground truth (docs/sim.md).

>>> syn = Synthesizer("countryside", frames=5, seed=1)
>>> f = syn.render(0)          # SimFrame: image, scan, gt_mask, what every pixel/point hit
>>> frame = syn.frame(0, f)    # labeler.frame.Frame, as a layout reader would give it
>>> syn.write("out/seq")       # native layout, loads with labeler.layouts.open_sequence
"""
from .camera import CameraModel, CameraView, Look
from .lidar import VLP32C_ELEVATIONS, LidarModel, LidarReturns
from .poses import ANTENNA, GNSS2LIDAR, GNSS_RATE, LIDAR_HEIGHT, Drive, GnssModel
from .scene import SimFrame, Synthesizer
from .world import CLASS_NAMES, SCENES, SceneConfig, World

__all__ = [
    "Synthesizer", "SimFrame", "SceneConfig", "World", "CLASS_NAMES", "SCENES",
    "CameraModel", "CameraView", "Look", "LidarModel", "LidarReturns", "VLP32C_ELEVATIONS",
    "Drive", "GnssModel", "ANTENNA", "GNSS2LIDAR", "GNSS_RATE", "LIDAR_HEIGHT",
]
