"""Synthetic sequences for bench_beyond: ``python -m bench.synth_beyond OUT --scene S --seed N
--frames F [--beams 16|32] [--width W --height H]``.

``--beams 16`` puts a VLP-16-like lidar (16 beams, -15..15 degrees every 2) on the synthetic
car instead of the VLP-32C: the sparse lidar whose single scan reaches least far.  The world
itself is the generator's (no edit); divided roads and crests come with its scene families.
"""
from __future__ import annotations

import argparse
import sys

VLP16_ELEVATIONS = tuple(float(e) for e in range(-15, 16, 2))


def main(argv=None) -> int:
    from roadtrace.datasets.synthetic.lidar import LidarModel
    from roadtrace.datasets.synthetic.scene import Synthesizer

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--scene", default="countryside")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--every", type=float, default=10.0)
    p.add_argument("--beams", type=int, choices=(16, 32), default=32)
    p.add_argument("--width", type=int, default=612)
    p.add_argument("--height", type=int, default=200)
    a = p.parse_args(argv)
    lidar = LidarModel(elevations=VLP16_ELEVATIONS) if a.beams == 16 else LidarModel()
    Synthesizer(a.scene, frames=a.frames, seed=a.seed, every=a.every, width=a.width, height=a.height,
                lidar=lidar).write(a.out, name=f"{a.scene}-{a.seed}-{a.beams}b")
    return 0


if __name__ == "__main__":
    sys.exit(main())
