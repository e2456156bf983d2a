"""``roadtrace synth OUT``: write a synthetic winter sequence (native layout) with ground truth."""
from __future__ import annotations

import argparse
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", metavar="OUT", help="output directory (a native sequence)")
    parser.add_argument("--scene", choices=("countryside", "suburb"), default="countryside")
    parser.add_argument("--family", default=None,
                        help="scene family (docs/sim.md): countryside, suburb, flat-shoulder, low-shoulder, "
                             "flush-yards, flush-country, divided, parked, curves-crests, bare-road, side-streets, "
                             "vibration; "
                             "overrides --scene")
    parser.add_argument("--lidar", choices=("vlp16", "vlp32c", "hdl64e", "os128"), default="vlp32c",
                        help="beam layout (default vlp32c)")
    parser.add_argument("--lidar-height", dest="lidar_height", type=float, default=None,
                        help="lidar mounting height over the ground, m (default: the sensor's, 2.1; "
                             "hdl64e 1.73 as on KITTI's car); the sequence records its wheel points")
    parser.add_argument("--fov", type=float, default=None,
                        help="camera horizontal field of view in degrees (default 87, f = 640 px at 1224)")
    parser.add_argument("--camera-z", dest="camera_z", type=float, default=-0.3,
                        help="camera height relative to the lidar, m (default -0.3)")
    parser.add_argument("--gnss-position-noise", dest="gnss_position_noise", type=float, default=0.03,
                        help="recorded poses: std of the east and north errors, m, smooth over 2 s "
                             "(default 0.03, RTK grade); the scene and its ground truth do not change")
    parser.add_argument("--gnss-heading-noise", dest="gnss_heading_noise", type=float, default=0.15,
                        help="recorded poses: std of the azimuth error, degrees, smooth over 3 s (default 0.15)")
    parser.add_argument("--gnss-heading-bias", dest="gnss_heading_bias", type=float, default=0.0,
                        help="recorded poses: degrees added to every azimuth (an INS misalignment; default 0)")
    parser.add_argument("--gnss-latency", dest="gnss_latency", type=float, default=0.0,
                        help="recorded poses: s by which the GNSS/INS stream lags the sensors (default 0)")
    parser.add_argument("--calib-error", dest="calib_error", default="0,0,0", metavar="YAW,PITCH,ROLL",
                        help="degrees by which the recorded lidar-camera calibration is off the camera "
                             "that renders the images (yaw left, pitch down, roll; default 0,0,0)")
    parser.add_argument("--frames", type=int, default=20, help="number of frames (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="random seed: same seed, same bytes")
    parser.add_argument("--every", type=float, default=10.0,
                        help="metres driven between frames (default 10, like the paper's test split)")
    parser.add_argument("--width", type=int, default=1224, help="image width in pixels (default 1224)")
    parser.add_argument("--height", type=int, default=400, help="image height in pixels (default 400)")
    parser.add_argument("--name", default=None, help="sequence name (default SCENE-SEED)")
    parser.add_argument("--weather", choices=("overcast", "sunny", "snowfall"), default=None,
                        help="lighting (default: drawn from the seed)")
    parser.add_argument("--surface", choices=("snowy", "mixed", "slushy", "bare"), default=None,
                        help="road surface (default: drawn from the seed)")
    parser.add_argument("--two-lane", dest="two_lane", choices=("yes", "no"), default=None,
                        help="force a two-lane or a single-lane road (default: drawn from the seed)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from .poses import GnssModel
    from .scene import Synthesizer, sensor_models
    from .world import SceneConfig, family_config

    if args.frames < 1:
        print("synth: --frames must be >= 1", file=sys.stderr)
        return 2
    overrides = {}
    if args.weather:
        overrides["weather"] = args.weather
    if args.surface:
        overrides["surface"] = args.surface
    if args.two_lane:
        overrides["two_lane"] = args.two_lane == "yes"
    try:
        if args.family:
            cfg = family_config(args.family, **overrides)
        else:
            cfg = SceneConfig.for_scene(args.scene, **overrides)
        lidar, camera = sensor_models(args.lidar, args.lidar_height, args.fov, args.camera_z,
                                      args.width, args.height)
        gnss = GnssModel(position_noise=args.gnss_position_noise, heading_noise=args.gnss_heading_noise,
                         heading_bias=args.gnss_heading_bias, latency=args.gnss_latency)
        err = args.calib_error.split(",")
        syn = Synthesizer(cfg.scene, frames=args.frames, seed=args.seed, every=args.every,
                          config=cfg, camera=camera, lidar=lidar, gnss=gnss, calibration_error=err)
    except ValueError as e:
        print(f"synth: {e}", file=sys.stderr)
        return 2
    t0 = time.time()

    def progress(i: int) -> None:
        if not args.quiet:
            el = time.time() - t0
            print(f"\rsynth: frame {i + 1}/{args.frames}  ({el / (i + 1):.1f} s/frame)", end="",
                  file=sys.stderr, flush=True)

    name = args.name or (f"{args.family}-{args.seed}" if args.family else None)
    out = syn.write(args.out, name=name, progress=progress)
    if not args.quiet:
        d = syn.describe()
        print(f"\nsynth: wrote {out} ({args.frames} frames, {d['poses']} poses at 20 Hz; "
              f"{d['scene']}, {'two' if d['two_lane'] else 'one'}-lane, {d['surface']} road, "
              f"{d['weather']})", file=sys.stderr)
    return 0
