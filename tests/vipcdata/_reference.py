"""Naive reference implementations (float64, brute force) that the fast code is checked against."""

import numpy as np


def ray_triangle_hits(origin, dirs, triangles, eps=1e-12):
    """Nearest hit distance of each ray against every triangle (Moller-Trumbore, no BVH).

    origin (3,), dirs (M, 3), triangles (F, 3, 3) -> (M,) distances, inf on a miss.
    """
    origin = np.asarray(origin, np.float64)
    best = np.full(len(dirs), np.inf)
    for start in range(0, len(triangles), 64):
        tri = triangles[start:start + 64]
        e1 = tri[:, 1] - tri[:, 0]
        e2 = tri[:, 2] - tri[:, 0]
        p = np.cross(dirs[:, None, :], e2[None])                  # (M, f, 3)
        det = np.einsum("fk,mfk->mf", e1, p)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - tri[:, 0]                                     # (f, 3)
        u = np.einsum("fk,mfk->mf", s, p) * inv
        q = np.cross(s, e1)                                        # (f, 3)
        v = np.einsum("mk,fk->mf", dirs, q) * inv
        t = np.einsum("fk,fk->f", e2, q)[None] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
    return best


def point_triangle_distance(points, triangles):
    """Distance from each (M, 3) point to the nearest of (F, 3, 3) triangles (brute force)."""
    best = np.full(len(points), np.inf)
    for tri in triangles:
        best = np.minimum(best, _distance_to_triangle(points, tri))
    return best


def _distance_to_triangle(p, tri):
    a, b, c = tri
    n = np.cross(b - a, c - a)
    n_len = np.linalg.norm(n)
    if n_len == 0:
        return np.full(len(p), np.inf)
    n = n / n_len
    # Projection inside the triangle: the plane distance; otherwise the nearest edge.
    d_plane = (p - a) @ n
    proj = p - d_plane[:, None] * n
    inside = np.ones(len(p), bool)
    for x, y in ((a, b), (b, c), (c, a)):
        inside &= (np.cross(y - x, proj - x) @ n) >= 0
    edge = np.min([_distance_to_segment(p, x, y) for x, y in ((a, b), (b, c), (c, a))], axis=0)
    return np.where(inside, np.abs(d_plane), edge)


def _distance_to_segment(p, a, b):
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def naive_farthest_point_indices(points, count, start=0, valid=None) -> np.ndarray:
    """Farthest point sampling of one cloud, one pick at a time: each pick the point farthest
    from those already picked, the first on ties. Points where ``valid`` is False are never
    picked; once the valid ones are all picked, the picks repeat.

    points (N, D) (an array or a CPU tensor), valid (N,) bool -> (count,) int64 indices.
    The reference of :mod:`vipcdata.fps_kernel`, through ``vipcdata.geometry.farthest_point_indices``
    and ``xmfnet.ops.sample_farthest_points``.
    """
    points = np.asarray(points, np.float64)
    nearest = np.full(len(points), np.inf) if valid is None else np.where(valid, np.inf, -1.0)
    chosen = [int(start)]
    for _ in range(count - 1):
        d = ((points - points[chosen[-1]]) ** 2).sum(1)
        nearest = np.where(nearest < 0, nearest, np.minimum(nearest, d))
        chosen.append(int(nearest.argmax()))
    return np.array(chosen[:count], np.int64)
