"""Occlusion-based partial clouds: the part of the surface a camera sees.

Two methods:

* ``samples`` (default): dense points uniform over the surface area, kept when the ray from the
  camera centre to the point meets no other surface first. The partial has the same uniform
  density as the complete cloud, whatever the distance, resolution or surface slant, so a model
  cannot tell visible points from the GT by their spacing.
* ``depth``: the view's depth map back-projected, one point per covered pixel centre, like a
  depth sensor: density falls with distance and with slant.

Reaching the count: with V distinct visible points and a target of N, V >= N keeps a random
N-subset (uniform density is preserved); V < N draws up to ``EXTRA_ROUNDS`` more dense samples
(``samples`` method) and, if still short, repeats randomly chosen visible points. The number of
distinct points is stored with each view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..cameras import View, project
from ..geometry import RayCaster, sample_surface
from ..sensors import sensor_partial

METHODS = ("samples", "depth")
EXTRA_ROUNDS = 3
# A sample counts as visible when the first hit along its ray is within this distance of it
# (object radius 1; Embree rays are float32, so hits carry ~1e-6 error at distance ~3).
VISIBILITY_TOLERANCE = 2e-5


@dataclass
class Partial:
    """points: (N, 3) float64 world frame; distinct: distinct points among them;
    visible_fraction: estimated fraction of the surface area visible (``samples``) or of the
    image covered (``depth``)."""

    points: np.ndarray
    distinct: int
    visible_fraction: float


def visible_mask(caster: RayCaster, view: View, points: np.ndarray) -> np.ndarray:
    """(M,) bool: which (M, 3) surface points the view's camera sees (unoccluded, in frame)."""
    center = view.center
    offset = points - center
    dist = np.linalg.norm(offset, axis=1)
    t, _ = caster.first_hit(center, offset / dist[:, None])
    uv, z = project(points, view.K, view.R, view.t)
    in_frame = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= view.width - 0.5) \
        & (uv[:, 1] >= -0.5) & (uv[:, 1] <= view.height - 0.5)
    return (t >= dist - VISIBILITY_TOLERANCE) & in_frame


def _reach_count(pool: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if len(pool) >= count:
        return pool[np.sort(rng.choice(len(pool), count, replace=False))]
    extra = pool[rng.choice(len(pool), count - len(pool), replace=True)]
    return np.concatenate([pool, extra])


def partial_from_samples(caster: RayCaster, view: View, triangles: np.ndarray, areas: np.ndarray,
                         dense: np.ndarray, count: int, rng: np.random.Generator) -> Partial:
    """Visible subset of ``dense`` (D, 3) uniform surface samples, brought to ``count`` points."""
    mask = visible_mask(caster, view, dense)
    pool = dense[mask]
    for _ in range(EXTRA_ROUNDS):
        if len(pool) >= count:
            break
        more, _ = sample_surface(triangles, len(dense), rng, areas)
        pool = np.concatenate([pool, more[visible_mask(caster, view, more)]])
    if len(pool) == 0:
        raise ValueError("no surface point is visible from this view")
    return Partial(_reach_count(pool, count, rng), min(len(pool), count), float(mask.mean()))


def partial_from_depth(view: View, depth: np.ndarray, count: int,
                       rng: np.random.Generator) -> Partial:
    """Back-project a (H, W) camera-z depth map (0 = background) to world points."""
    rows, cols = np.nonzero(depth > 0)
    if len(rows) == 0:
        raise ValueError("the depth map is empty")
    z = depth[rows, cols].astype(np.float64)
    K = view.K
    cam = np.stack([(cols - K[0, 2]) / K[0, 0] * z, (rows - K[1, 2]) / K[1, 1] * z, z], axis=1)
    world = (cam - view.t) @ view.R
    return Partial(_reach_count(world, count, rng), min(len(world), count),
                   float(len(rows) / depth.size))


def partial_from_sensor(view: View, code: np.ndarray, near: float, far: float, sensor,
                        count: int, key: int) -> Partial:
    """What ``sensor`` (a :class:`vipcdata.sensors.SensorModel`) measures of the view's depth
    map as stored, (H, W) uint16 codes with range [near, far], as ``count`` world points, every
    random number from the stream ``key``: :func:`vipcdata.sensors.sensor_partial`, which a
    loader applies to the same codes."""
    points, distinct = sensor_partial(sensor, code, near, far, view.K, view.R, view.t, count,
                                      key)
    return Partial(points, distinct, float(np.count_nonzero(code) / code.size))
