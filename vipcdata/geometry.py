"""Surface sampling, farthest point sampling and exact ray casting (Embree)."""

from __future__ import annotations

import numpy as np

MISS = np.inf


def triangle_areas(triangles: np.ndarray) -> np.ndarray:
    """(F,) areas of (F, 3, 3) triangles."""
    e1 = triangles[:, 1] - triangles[:, 0]
    e2 = triangles[:, 2] - triangles[:, 0]
    return np.linalg.norm(np.cross(e1, e2), axis=1) / 2.0


def sample_surface(triangles: np.ndarray, count: int, rng: np.random.Generator,
                   areas: np.ndarray | None = None):
    """Points uniform over surface area.

    Args:
        triangles: (F, 3, 3) float64.
    Returns:
        points (count, 3) float64 and (count,) int64 index of the triangle each lies on.
    """
    areas = triangle_areas(triangles) if areas is None else areas
    cdf = np.cumsum(areas)
    face = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = np.minimum(face, len(areas) - 1)
    r1 = np.sqrt(rng.random(count))
    r2 = rng.random(count)
    a, b, c = (triangles[face, i] for i in range(3))
    # Square-root warp makes (1-r1, r1(1-r2), r1 r2) uniform over the triangle.
    pts = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    return pts, face


def farthest_point_sampling(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices of ``count`` points chosen greedily, each the farthest from those already chosen.

    Args:
        points: (N, 3) float, N >= count.
    Returns:
        (count,) int64 indices, the first being ``start``.
    """
    n = len(points)
    if count > n:
        raise ValueError(f"cannot pick {count} of {n} points")
    # One contiguous array per axis: elementwise ufuncs on them beat (N, 3) reductions ~4x.
    x, y, z = (np.ascontiguousarray(points[:, i], dtype=np.float32) for i in range(3))
    dist = np.full(n, np.inf, dtype=np.float32)
    d = np.empty(n, dtype=np.float32)
    tmp = np.empty(n, dtype=np.float32)
    chosen = np.empty(count, dtype=np.int64)
    idx = start
    for i in range(count):
        chosen[i] = idx
        np.subtract(x, x[idx], out=d)
        d *= d
        for axis in (y, z):
            np.subtract(axis, axis[idx], out=tmp)
            tmp *= tmp
            d += tmp
        np.minimum(dist, d, out=dist)
        idx = int(dist.argmax())
    return chosen


class RayCaster:
    """First-hit ray casting against a triangle mesh with Embree (float32 rays).

    Args:
        vertices: (V, 3) float, faces: (F, 3) int.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import mesh_construction, rtcore_scene

        self._scene = rtcore_scene.EmbreeScene()
        tri = np.ascontiguousarray(np.asarray(vertices)[np.asarray(faces)], dtype=np.float32)
        # Keep a reference: the Embree geometry points into this buffer.
        self._mesh = mesh_construction.TriangleMesh(self._scene, tri)
        self._triangles = tri

    def first_hit(self, origins: np.ndarray, directions: np.ndarray):
        """Nearest intersection along each ray.

        Args:
            origins: (M, 3) or (3,) float; directions: (M, 3) float, unit length.
        Returns:
            t (M,) float64 hit distance (``inf`` for a miss) and (M,) int64 triangle index (-1).
        """
        directions = np.ascontiguousarray(directions, dtype=np.float32)
        origins = np.ascontiguousarray(np.broadcast_to(origins, directions.shape),
                                       dtype=np.float32)
        if len(directions) == 0:
            return np.zeros(0), np.zeros(0, np.int64)
        res = self._scene.run(origins, directions, output=1)
        prim = np.where(res["geomID"] >= 0, res["primID"], -1).astype(np.int64)
        t = np.where(prim >= 0, res["tfar"].astype(np.float64), MISS)
        return t, prim
