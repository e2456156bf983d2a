"""Objects placed along the road: poles, trees, signs, houses, fences, parked vehicles.

Placement is in road coordinates (s, d) and uses the world's cross-section layout, so a fence
stands at the yard's front, a house in the yard, a power pole beyond the ditch.
"""
from __future__ import annotations

import numpy as np

from . import objects as ob
from .columns import SI

WOOD = (0.16, 0.11, 0.075)
METAL = (0.32, 0.33, 0.35)
HOUSE_COLORS = [
    (0.42, 0.06, 0.045),  # Falu red
    (0.72, 0.52, 0.16),  # yellow
    (0.70, 0.70, 0.66),  # white
    (0.33, 0.35, 0.38),  # grey
    (0.20, 0.27, 0.38),  # blue-grey
    (0.26, 0.16, 0.09),  # brown
    (0.55, 0.44, 0.33),  # beige
]
# expected driveways per km of road (both sides), from World._driveways' lot lengths
DRIVEWAYS_PER_KM = {"suburb": 2 * 0.8 * 1000 / 26.0, "countryside": 2 * 0.5 * 1000 / 260.0}
CAR_COLORS = [
    (0.75, 0.75, 0.76), (0.02, 0.02, 0.025), (0.35, 0.36, 0.38), (0.40, 0.03, 0.03),
    (0.04, 0.09, 0.25), (0.55, 0.56, 0.58), (0.10, 0.16, 0.10), (0.70, 0.68, 0.62),
]


def vehicle(kind: str, pos: np.ndarray, yaw: float, color) -> list[ob.Prim]:
    """A car or a van standing at ``pos`` (ground, (3,)), heading ``yaw`` (radians, CCW from east)."""
    R = ob.rot_z(yaw)
    at = lambda x, y, z=0.0: pos + R @ np.array([x, y, z])  # noqa: E731
    if kind == "van":
        L, W, H, z0 = 5.3, 2.0, 2.05, 0.35
        prims = [ob.box(at(0, 0, z0), yaw, (L, W, H), ob.VEHICLE, color, "van")]
    elif kind == "car":
        L, W, z0 = 4.5, 1.8, 0.28
        prims = [
            ob.box(at(0, 0, z0), yaw, (L, W, 0.72), ob.VEHICLE, color, "car"),
            ob.box(at(-0.35, 0, z0 + 0.72), yaw, (2.5, 1.62, 0.5), ob.VEHICLE, color, "cabin"),
        ]
    else:
        raise ValueError(f"vehicle kind: must be car or van, got {kind!r}")
    wx = L / 2 - 0.9
    for x in (wx, -wx):
        for y in (W / 2 - 0.16, -W / 2 + 0.16):
            prims.append(ob.box(at(x, y), yaw, (0.66, 0.26, 0.64), ob.VEHICLE, (0.02, 0.02, 0.02)))
    return prims


def spruce(pos: np.ndarray, height: float, radius: float) -> list[ob.Prim]:
    trunk = ob.Cylinder(ob.TREE, np.array(WOOD), "plain", (), pos[:2].copy(), 0.12, pos[2] - 0.2, pos[2] + 1.0)
    crown = ob.Cone(ob.TREE, np.array([0.03, 0.055, 0.035]), "spruce", (), pos[:2].copy(), radius,
                    pos[2] + 0.6, pos[2] + height)
    return [trunk, crown]


def pole(pos, height, radius, color=WOOD, cls=ob.POLE, pattern="plain") -> ob.Cylinder:
    return ob.Cylinder(cls, np.array(color, float), pattern, (), np.asarray(pos[:2], float).copy(),
                       radius, pos[2] - 0.3, pos[2] + height)


def house(world, pos, yaw, length, depth, wall_h, rise, color, roof_color) -> list[ob.Prim]:
    walls = ob.box(pos - np.array([0, 0, 0.3]), yaw, (length, depth, wall_h + 0.3), ob.HOUSE, color,
                   "house", (wall_h,))
    roof = ob.gable_roof(pos + np.array([0, 0, wall_h]), yaw, length / 2 + 0.35, depth / 2 + 0.45, rise,
                         ob.ROOF, roof_color, "roof")
    return [walls, roof]


def _offroad(world, s, side, extra):
    """d of a point ``extra`` metres beyond the far-zone start (yard / field) on ``side``."""
    sp = world.side_params(s, side)
    far0 = world.layout(sp)[4][0]
    e = sp[SI["edge"], 0] + far0 + extra
    return e if side == 0 else -e


def populate(world, streams) -> list[ob.Prim]:
    """Every static object of the world; each kind draws from its own stream, in order along s."""
    L = world.length
    sub = world.cfg.scene == "suburb"
    out: list[ob.Prim] = []
    sign = lambda side: 1.0 if side == 0 else -1.0  # noqa: E731

    # poles: power line (countryside) or street lamps (suburb) on one side
    rng = streams("poles")
    side = int(rng.integers(2))
    s = rng.uniform(0, 20)
    while s < L:
        if sub:
            sp = world.side_params(s, side)
            d = sign(side) * (sp[SI["edge"], 0] + rng.uniform(0.5, 1.2))
            p, h = world.place(s, d)
            out.append(pole(p, 7.0, 0.08, METAL))
            head = p + np.array([0, 0, 7.0]) + np.array([-np.sin(h), np.cos(h), 0]) * (-sign(side) * 0.6)
            out.append(ob.box(head, h, (0.5, 0.25, 0.18), ob.POLE, (0.25, 0.25, 0.25)))
            s += rng.uniform(28.0, 40.0)
        else:
            d = _offroad(world, s, side, rng.uniform(0.8, 4.0))
            p, h = world.place(s, d)
            out.append(pole(p, 9.0, 0.13))
            out.append(ob.box(p + np.array([0, 0, 8.5]), h + np.pi / 2, (1.8, 0.1, 0.1), ob.POLE, WOOD))
            s += rng.uniform(45.0, 60.0)

    # snow poles at the road edge (countryside) and traffic signs
    if not sub:
        for side in (0, 1):
            rng = streams(f"snowpoles{side}")
            s = rng.uniform(0, 40)
            while s < L:
                sp = world.side_params(s, side)
                d = sign(side) * (sp[SI["edge"], 0] + rng.uniform(0.4, 0.9))
                p, _ = world.place(s, d)
                out.append(pole(p, 1.3, 0.025, (0.45, 0.20, 0.05), pattern="snowpole"))
                s += rng.uniform(40.0, 80.0)
    rng = streams("signs")
    s = rng.uniform(30, 150)
    while s < L:
        side = int(rng.integers(2))
        sp = world.side_params(s, side)
        d = sign(side) * (sp[SI["edge"], 0] + rng.uniform(0.6, 1.4))
        p, h = world.place(s, d)
        plate = [(0.05, 0.15, 0.55), (0.75, 0.6, 0.05), (0.6, 0.05, 0.04)][int(rng.integers(3))]
        if not world.in_side_street(s, side):
            out.append(pole(p, 2.2, 0.035, METAL))
            out.append(ob.box(p + np.array([0, 0, 2.0]), h + np.pi / 2, (0.7, 0.04, 0.7), ob.POLE, plate))
        s += rng.uniform(120.0, 300.0)

    # trees: scattered spruces in the field / yard zone and at the forest edge
    density = 0.05 if sub else 0.035  # per metre per side
    for side in (0, 1):
        rng = streams(f"trees{side}")
        s = rng.exponential(1.0 / density)
        while s < L:
            sp = world.side_params(s, side)
            room = sp[SI["etree"], 0] - world.layout(sp)[4][0] - 1.0
            if room < 1.0:
                extra = room + rng.uniform(0.0, 1.5)  # at the forest edge
            else:
                extra = rng.uniform(1.0, min(room, 40.0))
            d = _offroad(world, s, side, extra)
            p, _ = world.place(s, d)
            hgt = rng.uniform(3.0, 14.0)
            crown = hgt * rng.uniform(0.16, 0.24)
            if not world.in_side_street(s, side, margin=3.0):
                out.extend(spruce(p, hgt, crown))
            s += rng.exponential(1.0 / density)

    # the forest's front row: spruces standing in front of the canopy heightfield
    for side in (0, 1):
        rng = streams(f"forest_front{side}")
        s = rng.uniform(0, 3)
        while s < L:
            sp = world.side_params(s, side)
            gap = sp[SI["etree"], 0] - world.layout(sp)[4][0]
            if gap < 25.0:
                for _ in range(1 + int(rng.random() < 0.5)):
                    extra = max(gap + rng.uniform(-7.0, 0.5), 0.5)
                    d = _offroad(world, s + rng.uniform(-1.0, 1.0), side, extra)
                    p, _ = world.place(s, d)
                    hgt = rng.uniform(6.0, 17.0)
                    if world.in_side_street(s, side, margin=3.0):
                        continue
                    out.append(ob.Cone(ob.TREE, np.array([0.03, 0.055, 0.035]), "spruce", (), p[:2].copy(),
                                       hgt * rng.uniform(0.15, 0.21), p[2] + 0.35, p[2] + hgt))
            s += rng.uniform(2.5, 4.5)

    # lots: houses, fences, parked cars on driveways
    p_park = min(1.0, world.cfg.parked_per_km / DRIVEWAYS_PER_KM[world.cfg.scene])
    lot_rng = [streams("lot_objects0"), streams("lot_objects1")]
    for side, s0, s1, a, b in world.lots:
        rng = lot_rng[side]
        sg = sign(side)
        if sub and rng.random() < 0.88:
            length = min(rng.uniform(8.0, 14.0), s1 - s0 - 2.0)
            sc = 0.5 * (s0 + s1) + rng.uniform(-1.0, 1.0)
            depth = rng.uniform(7.0, 10.0)
            d = _offroad(world, sc, side, rng.uniform(4.0, 9.0) + depth / 2)
            p, h = world.place(sc, d)
            color = HOUSE_COLORS[int(rng.integers(len(HOUSE_COLORS)))]
            roof = (0.8, 0.82, 0.86) if rng.random() < 0.7 else (0.12, 0.12, 0.13)
            if not world.in_side_street(sc, side, margin=length / 2 + 1.0):
                out.extend(house(world, p, h + rng.uniform(-0.08, 0.08), length, depth,
                                 rng.uniform(2.7, 5.5), rng.uniform(1.5, 3.0), color, roof))
        elif not sub and a > 0 and rng.random() < 0.5:
            sc = 0.5 * (a + b)
            depth = rng.uniform(8.0, 11.0)
            d = _offroad(world, sc, side, rng.uniform(15.0, 30.0))
            p, h = world.place(sc, d)
            color = HOUSE_COLORS[int(rng.integers(len(HOUSE_COLORS)))]
            parts = house(world, p, h + rng.uniform(-0.3, 0.3), rng.uniform(9.0, 14.0), depth,
                          rng.uniform(2.8, 5.0), rng.uniform(1.8, 3.0), color, (0.8, 0.82, 0.86))
            if not world.in_side_street(sc, side, margin=8.0):
                out.extend(parts)
        if sub and rng.random() < 0.55:
            hedge = rng.random() < 0.35
            spans = [(s0 + 0.3, s1 - 0.3)]
            if a > 0:
                spans = [(s0 + 0.3, a - 0.3), (b + 0.3, s1 - 0.3)]
            col = (0.3, 0.22, 0.15) if rng.random() < 0.5 else (0.62, 0.6, 0.55)
            for lo, hi in spans:
                n_piece = int(np.ceil((hi - lo) / 5.0))
                if hi - lo < 0.4:
                    continue
                edges = np.linspace(lo, hi, n_piece + 1)
                for pos, end in zip(edges[:-1], edges[1:]):
                    mid_s = 0.5 * (pos + end)
                    if world.in_side_street(mid_s, side, margin=2.5):
                        continue
                    d = _offroad(world, mid_s, side, -0.1)
                    p, h = world.place(mid_s, d)
                    if hedge:
                        out.append(ob.box(p - np.array([0, 0, 0.1]), h, (end - pos, 0.7, 1.5),
                                          ob.FENCE, (0.03, 0.07, 0.035), "hedge"))
                    else:
                        out.append(ob.box(p - np.array([0, 0, 0.1]), h, (end - pos, 0.06, 1.15),
                                          ob.FENCE, col, "fence"))
        if a > 0 and rng.random() < p_park:
            sc = 0.5 * (a + b)
            d = _offroad(world, sc, side, rng.uniform(1.5, 4.0))
            p, h = world.place(sc, d)
            kind = "van" if rng.random() < 0.25 else "car"
            out.extend(vehicle(kind, p, h + sg * np.pi / 2 + rng.uniform(-0.1, 0.1),
                               CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]))

    # cars parked on the left edge of a two-lane road (suburb), never in the ego lane
    if sub and world.two_lane:
        rng = streams("parked")
        gap = 1000.0 / max(world.cfg.parked_per_km * 0.3, 1e-6)
        s = 40.0 + rng.exponential(gap)
        while s < L - 40:
            edge = world.side_params(s, 0)[SI["edge"], 0]
            p, h = world.place(s, edge - 1.05)
            out.extend(vehicle("car", p, h + rng.uniform(-0.04, 0.04),
                               CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]))
            world.parked_on_road.append(float(s))
            s += rng.exponential(gap)
    return out
