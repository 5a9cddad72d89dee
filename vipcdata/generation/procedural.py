"""Seeded part-based shape families for the 8 ShapeNet-ViPC benchmark categories.

Each generator assembles primitives (boxes, cylinders, frusta, ellipsoids, convex hulls) with
drawn proportions, part counts and optional parts, then fuses them into one watertight surface
(manifold union) so that the complete cloud holds no points buried inside overlapping parts.
Frame: +y up, the long axis along z with the front toward -z; sizes in arbitrary units (the
generator normalises every object to the unit sphere afterwards).
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

SECTIONS = 24

PALETTES = {
    "airplane": [(0.85, 0.86, 0.88), (0.55, 0.6, 0.65), (0.9, 0.9, 0.8), (0.3, 0.35, 0.45)],
    "cabinet": [(0.55, 0.38, 0.22), (0.8, 0.75, 0.65), (0.3, 0.3, 0.32), (0.9, 0.9, 0.9)],
    "car": [(0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.85, 0.85, 0.85), (0.15, 0.15, 0.15),
            (0.9, 0.7, 0.1)],
    "chair": [(0.5, 0.32, 0.18), (0.2, 0.2, 0.22), (0.75, 0.2, 0.2), (0.85, 0.8, 0.7)],
    "lamp": [(0.9, 0.85, 0.7), (0.2, 0.2, 0.2), (0.7, 0.55, 0.2), (0.6, 0.75, 0.8)],
    "sofa": [(0.35, 0.4, 0.55), (0.6, 0.5, 0.4), (0.25, 0.25, 0.25), (0.7, 0.3, 0.25)],
    "table": [(0.6, 0.42, 0.25), (0.85, 0.85, 0.82), (0.25, 0.2, 0.15), (0.5, 0.5, 0.55)],
    "watercraft": [(0.9, 0.9, 0.92), (0.2, 0.3, 0.5), (0.6, 0.15, 0.1), (0.3, 0.3, 0.3)],
}


def _box(center, size, angles=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    T = trimesh.transformations.euler_matrix(*angles)
    T[:3, 3] = center
    return trimesh.creation.box(extents=size, transform=T)


def _cylinder(p0, p1, radius, sections=SECTIONS) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], float),
                                     sections=sections)


def _frustum(p0, p1, r0, r1, sections=SECTIONS) -> trimesh.Trimesh:
    """Truncated cone from radius r0 at p0 to r1 at p1 (convex hull of two rings)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    a = np.linspace(0, 2 * math.pi, sections, endpoint=False)
    ring = np.cos(a)[:, None] * u + np.sin(a)[:, None] * v
    return trimesh.convex.convex_hull(np.concatenate([p0 + r0 * ring, p1 + max(r1, 1e-3) * ring]))


def _ellipsoid(center, radii) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=3)
    m.apply_scale(1.0)
    m.vertices = m.vertices * np.asarray(radii) + np.asarray(center)
    return m


def _hull(points) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, float))


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def airplane(rng):
    L, r = _u(rng, 1.6, 2.4), _u(rng, 0.07, 0.15)
    parts = [_ellipsoid((0, 0, 0), (r, r * _u(rng, 0.9, 1.2), L / 2))]
    span, chord = _u(rng, 1.2, 2.3), _u(rng, 0.18, 0.45)
    sweep, dihedral = math.radians(_u(rng, 0, 38)), math.radians(_u(rng, -3, 8))
    wing_z, wing_y = _u(rng, -0.15, 0.15) * L, _u(rng, -0.6, 0.5) * r
    for side in (-1, 1):
        half = span / 2
        cx = side * half / 2 * math.cos(dihedral)
        cz = wing_z + half / 2 * math.tan(sweep)
        parts.append(_box((cx, wing_y + half / 2 * math.sin(dihedral) * 1, cz),
                          (half, 0.03, chord), (0.0, side * -sweep, side * dihedral)))
    n_engines = int(rng.choice([0, 2, 2, 4]))
    for k in range(n_engines):
        side = -1 if k % 2 == 0 else 1
        x = side * span * (0.18 if k < 2 else 0.34)
        z = wing_z + abs(x) * math.tan(sweep) - chord * 0.3
        er = _u(rng, 0.04, 0.07)
        parts.append(_cylinder((x, wing_y - er, z - 0.2), (x, wing_y - er, z + 0.15), er))
    tail_span, tail_chord = span * _u(rng, 0.3, 0.45), chord * _u(rng, 0.5, 0.8)
    t_tail = rng.random() < 0.25
    fin_h = _u(rng, 0.2, 0.45)
    tail_z = L / 2 * 0.85
    parts.append(_box((0, r + fin_h / 2 - 0.02, tail_z - tail_chord * 0.2),
                      (0.03, fin_h, tail_chord * 1.2), (-math.radians(_u(rng, 10, 35)), 0, 0)))
    ty = r + fin_h - 0.03 if t_tail else 0.0
    parts.append(_box((0, ty, tail_z), (tail_span, 0.025, tail_chord)))
    return parts


def cabinet(rng):
    w, h, d = _u(rng, 0.6, 1.4), _u(rng, 0.6, 2.0), _u(rng, 0.35, 0.7)
    leg_h = _u(rng, 0.05, 0.2) if rng.random() < 0.5 else 0.0
    body = _box((0, leg_h + h / 2, 0), (w, h, d))
    parts = [body]
    rows = int(rng.integers(1, 5))
    cols = int(rng.integers(1, 3))
    for i in range(rows):
        for j in range(cols):
            cw, ch = w / cols, h / rows
            cx, cy = -w / 2 + cw * (j + 0.5), leg_h + ch * (i + 0.5)
            parts.append(_box((cx, cy, -d / 2 - 0.01), (cw * 0.9, ch * 0.88, 0.02)))
            parts.append(_box((cx + cw * 0.3 * (1 if j % 2 else -1) * (cols > 1), cy,
                               -d / 2 - 0.04), (min(0.12, cw * 0.3), 0.03, 0.05)))
    if leg_h > 0:
        for sx in (-1, 1):
            for sz in (-1, 1):
                parts.append(_box((sx * (w / 2 - 0.05), leg_h / 2 + 0.01, sz * (d / 2 - 0.05)),
                                  (0.06, leg_h + 0.02, 0.06)))
    if rng.random() < 0.5:
        parts.append(_box((0, leg_h + h + 0.02, 0), (w + 0.06, 0.04, d + 0.04)))
    return parts


def car(rng):
    L, W, H = _u(rng, 1.8, 2.3), _u(rng, 0.75, 0.95), _u(rng, 0.25, 0.4)
    clear = _u(rng, 0.12, 0.2)
    nose = _u(rng, 0.05, 0.15)
    body = _hull([(sx * W / 2, y, z) for sx in (-1, 1)
                  for y, z in ((clear, -L / 2), (clear + H * 0.6, -L / 2 - nose),
                               (clear + H, -L / 2 + 0.2), (clear + H, L / 2 - 0.05),
                               (clear, L / 2), (clear + H * 0.8, L / 2))])
    parts = [body]
    truck = rng.random() < 0.2
    cab_len = L * (_u(rng, 0.25, 0.35) if truck else _u(rng, 0.4, 0.62))
    cab_z = -L / 2 + L * 0.3 if truck else _u(rng, -0.1, 0.15) * L
    cab_h = _u(rng, 0.2, 0.35)
    slope = cab_len * _u(rng, 0.1, 0.3)
    parts.append(_hull([(sx * W / 2 * 0.9, y, z) for sx in (-1, 1)
                        for y, z in ((clear + H - 0.01, cab_z - cab_len / 2),
                                     (clear + H - 0.01, cab_z + cab_len / 2),
                                     (clear + H + cab_h, cab_z - cab_len / 2 + slope),
                                     (clear + H + cab_h, cab_z + cab_len / 2 - slope * 0.6))]))
    wr = _u(rng, 0.14, 0.21)
    for sz in (-1, 1):
        for sx in (-1, 1):
            z = sz * (L / 2 - _u(rng, 0.3, 0.4) * 1.0)
            parts.append(_cylinder((sx * W / 2 - sx * 0.12, wr, z), (sx * W / 2 + sx * 0.02,
                                                                     wr, z), wr))
    if not truck and rng.random() < 0.3:
        parts.append(_box((0, clear + H + 0.08, L / 2 - 0.1), (W * 0.9, 0.03, 0.15)))
        for sx in (-1, 1):
            parts.append(_box((sx * W * 0.3, clear + H + 0.04, L / 2 - 0.1), (0.04, 0.1, 0.04)))
    return parts


def chair(rng):
    w, d, t = _u(rng, 0.8, 1.1), _u(rng, 0.75, 1.0), _u(rng, 0.06, 0.14)
    h = _u(rng, 0.8, 1.0)
    parts = [_box((0, h, 0), (w, t, d))]
    base = rng.choice(["legs", "legs", "pedestal", "sled"])
    if base == "legs":
        lr = _u(rng, 0.03, 0.06)
        splay = _u(rng, 0.0, 0.12)
        for sx in (-1, 1):
            for sz in (-1, 1):
                top = (sx * (w / 2 - lr * 1.5), h, sz * (d / 2 - lr * 1.5))
                bottom = (top[0] + sx * splay, 0.0, top[2] + sz * splay)
                if rng.random() < 0.5:
                    parts.append(_cylinder(bottom, top, lr, 12))
                else:
                    parts.append(_hull([np.add(p, (ox, 0, oz)) for p in (bottom, top)
                                        for ox in (-lr, lr) for oz in (-lr, lr)]))
    elif base == "pedestal":
        parts.append(_cylinder((0, 0.12, 0), (0, h, 0), _u(rng, 0.04, 0.07), 16))
        n = int(rng.integers(4, 6))
        for k in range(n):
            a = 2 * math.pi * k / n
            parts.append(_cylinder((0, 0.1, 0), (0.45 * math.cos(a), 0.04, 0.45 * math.sin(a)),
                                   0.035, 10))
    else:
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.05)
            parts.append(_cylinder((x, 0.03, -d / 2), (x, 0.03, d / 2), 0.03, 10))
            for sz in (-1, 1):
                parts.append(_cylinder((x, 0.03, sz * d * 0.35), (x, h, sz * d * 0.35), 0.03, 10))
    back_h, tilt = _u(rng, 0.6, 1.1), math.radians(_u(rng, 0, 18))
    zb = d / 2 - 0.04
    if rng.random() < 0.6:
        parts.append(_box((0, h + back_h / 2, zb + back_h / 2 * math.sin(tilt)),
                          (w, back_h, _u(rng, 0.04, 0.1)), (-tilt, 0, 0)))
    else:
        n = int(rng.integers(2, 6))
        for k in range(n):
            x = -w / 2 + 0.05 + (w - 0.1) * k / (n - 1)
            parts.append(_cylinder((x, h, zb), (x, h + back_h, zb + back_h * math.sin(tilt)),
                                   0.025, 10))
        parts.append(_box((0, h + back_h, zb + back_h * math.sin(tilt)), (w, 0.12, 0.06),
                          (-tilt, 0, 0)))
    if rng.random() < 0.35:
        ah = _u(rng, 0.2, 0.35)
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.03)
            parts.append(_box((x, h + ah, 0), (0.07, 0.05, d * 0.85)))
            parts.append(_box((x, h + ah / 2, -d * 0.3), (0.05, ah, 0.05)))
    return parts


def lamp(rng):
    kind = rng.choice(["table", "floor", "desk"])
    base_r = _u(rng, 0.2, 0.4)
    base_h = _u(rng, 0.04, 0.12)
    parts = [_cylinder((0, 0, 0), (0, base_h, 0), base_r) if rng.random() < 0.7 else
             _box((0, base_h / 2, 0), (base_r * 1.8, base_h, base_r * 1.8))]
    stem_r = _u(rng, 0.02, 0.05)
    if kind == "desk":
        a1, a2 = math.radians(_u(rng, 10, 40)), math.radians(_u(rng, 40, 110))
        l1, l2 = _u(rng, 0.6, 1.0), _u(rng, 0.5, 0.9)
        p0 = np.array([0, base_h, 0])
        p1 = p0 + l1 * np.array([0, math.cos(a1), -math.sin(a1)])
        p2 = p1 + l2 * np.array([0, math.cos(a2), -math.sin(a2)])
        parts += [_cylinder(p0, p1, stem_r, 12), _cylinder(p1, p2, stem_r, 12),
                  _ellipsoid(p1, (stem_r * 1.8,) * 3)]
        tip = p2 + np.array([0, -0.05, -0.05])
        parts.append(_frustum(p2, tip + np.array([0, -0.2, -0.12]), 0.06, _u(rng, 0.15, 0.25)))
        return parts
    stem_h = _u(rng, 1.6, 2.4) if kind == "floor" else _u(rng, 0.4, 0.9)
    if rng.random() < 0.5 and kind == "table":
        parts.append(_ellipsoid((0, base_h + stem_h * 0.45, 0),
                                (_u(rng, 0.15, 0.3), stem_h * 0.45, _u(rng, 0.15, 0.3))))
    else:
        parts.append(_cylinder((0, 0, 0), (0, base_h + stem_h, 0), stem_r, 12))
    top = base_h + stem_h
    shade_h = _u(rng, 0.3, 0.6)
    r_top, r_bot = _u(rng, 0.1, 0.3), _u(rng, 0.25, 0.5)
    if rng.random() < 0.3:
        r_top, r_bot = r_bot * 0.5, r_bot * 0.5
    parts.append(_frustum((0, top - shade_h * 0.6, 0), (0, top + shade_h * 0.4, 0), r_bot, r_top))
    return parts


def sofa(rng):
    w, d, h = _u(rng, 1.8, 2.8), _u(rng, 0.8, 1.05), _u(rng, 0.3, 0.45)
    leg = _u(rng, 0.04, 0.15) if rng.random() < 0.6 else 0.0
    parts = [_box((0, leg + h / 2, 0), (w, h, d))]
    back_h, back_t = _u(rng, 0.35, 0.7), _u(rng, 0.15, 0.3)
    tilt = math.radians(_u(rng, 0, 12))
    parts.append(_box((0, leg + h + back_h / 2 - 0.05, d / 2 - back_t / 2), (w, back_h + 0.1,
                                                                            back_t), (-tilt, 0, 0)))
    arm_w = _u(rng, 0.1, 0.3)
    if rng.random() < 0.85:
        arm_h = _u(rng, 0.15, 0.35)
        for sx in (-1, 1):
            parts.append(_box((sx * (w / 2 - arm_w / 2), leg + h + arm_h / 2 - 0.05, 0),
                              (arm_w, arm_h + 0.1, d)))
    n = int(rng.integers(1, 4))
    cw = (w - 2 * arm_w) / n
    for k in range(n):
        parts.append(_box((-w / 2 + arm_w + cw * (k + 0.5), leg + h + 0.05, -back_t / 2 + 0.02),
                          (cw * 0.96, 0.12, d - back_t - 0.02)))
    if rng.random() < 0.25:
        side = rng.choice([-1, 1])
        ext = _u(rng, 0.6, 1.0)
        parts.append(_box((side * (w / 2 - 0.4), leg + h / 2, -d / 2 - ext / 2 + 0.05),
                          (0.8, h, ext + 0.1)))
    if leg > 0:
        for sx in (-1, 1):
            for sz in (-1, 1):
                parts.append(_cylinder((sx * (w / 2 - 0.1), 0, sz * (d / 2 - 0.1)),
                                       (sx * (w / 2 - 0.1), leg + 0.02, sz * (d / 2 - 0.1)),
                                       0.03, 10))
    return parts


def table(rng):
    h, t = _u(rng, 0.6, 1.0), _u(rng, 0.03, 0.08)
    round_top = rng.random() < 0.3
    if round_top:
        r = _u(rng, 0.5, 0.9)
        w = d = 2 * r
        parts = [_cylinder((0, h - t, 0), (0, h, 0), r, 40)]
    else:
        w, d = _u(rng, 1.0, 2.4), _u(rng, 0.6, 1.2)
        parts = [_box((0, h - t / 2, 0), (w, t, d))]
    kind = rng.choice(["legs", "legs", "pedestal", "trestle"])
    if kind == "pedestal" or (round_top and rng.random() < 0.5):
        parts.append(_cylinder((0, 0.04, 0), (0, h - t, 0), _u(rng, 0.04, 0.12), 16))
        parts.append(_cylinder((0, 0, 0), (0, 0.05, 0), _u(rng, 0.25, 0.45), 32))
    elif kind == "trestle":
        for sx in (-1, 1):
            x = sx * (w / 2 - 0.15)
            parts.append(_box((x, (h - t) / 2, 0), (0.06, h - t, d * 0.7)))
            parts.append(_box((x, 0.03, 0), (0.1, 0.06, d * 0.8)))
        parts.append(_box((0, (h - t) * 0.3, 0), (w - 0.3, 0.06, 0.06)))
    else:
        inset = _u(rng, 0.03, 0.15)
        lr = _u(rng, 0.025, 0.06)
        for sx in (-1, 1):
            for sz in (-1, 1):
                x = sx * (w / 2 * (0.7 if round_top else 1) - inset)
                z = sz * (d / 2 * (0.7 if round_top else 1) - inset)
                if rng.random() < 0.5:
                    parts.append(_cylinder((x, 0, z), (x, h - t + 0.01, z), lr, 12))
                else:
                    parts.append(_box((x, (h - t) / 2, z), (2 * lr, h - t + 0.02, 2 * lr)))
        if rng.random() < 0.4:
            parts.append(_box((0, _u(rng, 0.1, 0.3), 0), (w - 2 * inset, 0.03, d - 2 * inset)))
        if not round_top and rng.random() < 0.5:
            for sz in (-1, 1):
                parts.append(_box((0, h - t - 0.05, sz * (d / 2 - inset)), (w - 2 * inset,
                                                                            0.1, 0.03)))
    return parts


def watercraft(rng):
    L, W, D = _u(rng, 1.6, 2.6), _u(rng, 0.35, 0.7), _u(rng, 0.2, 0.4)
    bow, flat = _u(rng, 0.25, 0.5) * L, _u(rng, 0.3, 0.8)
    deck = [(sx * W / 2, D, z) for sx in (-1, 1) for z in (L / 2, -L / 2 + bow)]
    keel = [(sx * W / 2 * flat, 0.0, z) for sx in (-1, 1) for z in (L / 2 * 0.95, -L / 2 + bow)]
    parts = [_hull(deck + keel + [(0, D * 1.1, -L / 2), (0, D * 0.3, -L / 2 + 0.05)])]
    kind = rng.choice(["motor", "sail", "ship"])
    if kind == "sail":
        mh = _u(rng, 1.0, 1.8)
        mz = _u(rng, -0.15, 0.05) * L
        parts.append(_cylinder((0, D * 0.5, mz), (0, D + mh, mz), 0.02, 10))
        parts.append(_hull([(0, D + 0.1, mz + 0.02), (0, D + mh * 0.95, mz + 0.02),
                            (0, D + 0.1, mz + _u(rng, 0.5, 0.9)), (0.01, D + 0.1, mz + 0.3)]))
        if rng.random() < 0.5:
            parts.append(_hull([(0, D + 0.1, mz - 0.02), (0, D + mh * 0.8, mz - 0.02),
                                (0, D + 0.1, -L / 2 + bow * 0.3), (0.01, D + 0.1, mz - 0.3)]))
    else:
        levels = int(rng.integers(1, 4 if kind == "ship" else 2))
        cw, cl, ch = W * _u(rng, 0.5, 0.85), L * _u(rng, 0.2, 0.5), _u(rng, 0.12, 0.25)
        cz = _u(rng, -0.05, 0.25) * L
        y = D
        for _ in range(levels):
            parts.append(_box((0, y + ch / 2 - 0.01, cz), (cw, ch, cl)))
            y += ch - 0.01
            cw, cl = cw * 0.8, cl * 0.7
        if kind == "ship":
            for k in range(int(rng.integers(0, 3))):
                z = cz + (k - 0.5) * 0.25
                parts.append(_cylinder((0, y - 0.05, z), (0, y + _u(rng, 0.15, 0.3), z),
                                       _u(rng, 0.05, 0.09), 16))
    return parts


GENERATORS = {"airplane": airplane, "cabinet": cabinet, "car": car, "chair": chair,
              "lamp": lamp, "sofa": sofa, "table": table, "watercraft": watercraft}


def build(category: str, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """One watertight, coloured shape of ``category`` (a single-part list, for the loader)."""
    if category not in GENERATORS:
        raise ValueError(f"unknown procedural category {category!r}; choose from "
                         f"{', '.join(GENERATORS)}")
    parts = GENERATORS[category](rng)
    mesh = trimesh.boolean.union(parts, engine="manifold")
    palette = PALETTES[category]
    base = np.asarray(palette[int(rng.integers(len(palette)))])
    color = np.clip(base + rng.uniform(-0.06, 0.06, 3), 0, 1)
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh, face_colors=np.tile(np.append(np.round(color * 255), 255).astype(np.uint8),
                                  (len(mesh.faces), 1)))
    return [mesh]


def parse_spec(spec: str) -> list[tuple[str, int]]:
    """``"airplane:50,chair:20"`` -> [("airplane", 50), ("chair", 20)]; ``all:N`` = every family."""
    out = []
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        name, _, count = item.partition(":")
        name = name.strip().lower()
        try:
            n = int(count) if count else 1
        except ValueError:
            raise ValueError(f"--procedural {spec!r}: {count!r} is not a count") from None
        if n < 0:
            raise ValueError(f"--procedural {spec!r}: negative count")
        names = list(GENERATORS) if name == "all" else [name]
        for nm in names:
            if nm not in GENERATORS:
                raise ValueError(f"--procedural: unknown category {nm!r}; choose from "
                                 f"{', '.join(GENERATORS)} or all")
            out.append((nm, n))
    if not out:
        raise ValueError("--procedural: empty spec")
    return out
