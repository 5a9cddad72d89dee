"""Depth, silhouettes and partials checked against independent ray casting."""

import json

import cv2
import numpy as np
import pytest
import trimesh
from _reference import point_triangle_distance, ray_triangle_hits

from vipcdata import layout
from vipcdata.cameras import View, pixel_rays
from vipcdata.generation.generate import (
    GenerateConfig,
    generate,
    load_task_object,
    procedural_tasks,
)
from vipcdata.images import decode_depth


def _object_and_views(root, key, task, seed=0):
    meta = json.loads((key.dir(root, layout.VIEW_DIR) / "cameras.json").read_text())
    return load_task_object(task, seed), meta


def _stored_depth(root, key, v, rec):
    code = cv2.imread(str(key.dir(root, layout.VIEW_DIR) / "depth" / f"{v:02d}.png"),
                      cv2.IMREAD_UNCHANGED)
    assert code.dtype == np.uint16
    return decode_depth(code, rec["depth_near"], rec["depth_far"])


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def test_depth_and_silhouette_match_brute_force_ray_casting(small_tree):
    tasks = {t.key: t for t in procedural_tasks([("airplane", 2), ("chair", 2), ("lamp", 2)], 0)}
    for key in layout.complete_objects(small_tree)[::2]:
        obj, meta = _object_and_views(small_tree, key, tasks[key])
        tri = obj.triangles
        for v, rec in enumerate(meta["views"][:2]):
            view = View.from_json(rec)
            H, W = view.height, view.width
            jj, ii = np.mgrid[0:H, 0:W]
            pix = np.stack([ii.ravel(), jj.ravel()], 1).astype(np.float64)
            origin, dirs, z_per_unit = pixel_rays(view.K, view.R, view.t, pix)
            t = ray_triangle_hits(origin, dirs, tri)
            ref_depth = np.where(np.isfinite(t), t * z_per_unit, 0).reshape(H, W)
            sil = cv2.imread(str(key.dir(small_tree, layout.VIEW_DIR) / "silhouette" /
                                 f"{v:02d}.png"), cv2.IMREAD_UNCHANGED) > 0
            ref_sil = ref_depth > 0
            assert _iou(sil, ref_sil) >= 0.999
            depth = _stored_depth(small_tree, key, v, rec)
            both = sil & ref_sil
            assert np.median(np.abs(depth[both] - ref_depth[both])) <= 1e-4
            assert np.abs(depth[both] - ref_depth[both]).max() <= 1e-3


def test_default_size_silhouette_and_depth_agree_with_trimesh_embree(tmp_path):
    """At the default 224 px, against trimesh's own Embree ray interface."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    tasks = procedural_tasks([("car", 1)], seed=3)
    cfg = GenerateConfig(views=3, seed=3)
    generate(tasks, tmp_path, cfg, progress=False, log=lambda m: None)
    key = tasks[0].key
    obj, meta = _object_and_views(tmp_path, key, tasks[0], seed=3)
    mesh = trimesh.Trimesh(obj.vertices, obj.faces, process=False)
    caster = RayMeshIntersector(mesh)
    for v, rec in enumerate(meta["views"]):
        view = View.from_json(rec)
        jj, ii = np.mgrid[0:224, 0:224]
        pix = np.stack([ii.ravel(), jj.ravel()], 1).astype(np.float64)
        origin, dirs, z_per_unit = pixel_rays(view.K, view.R, view.t, pix)
        locs, ray_idx, _ = caster.intersects_location(np.tile(origin, (len(dirs), 1)), dirs,
                                                      multiple_hits=False)
        ref = np.zeros(len(dirs))
        ref[ray_idx] = (locs - origin) @ view.R[2]  # camera z of the hit
        ref = ref.reshape(224, 224)
        sil = cv2.imread(str(key.dir(tmp_path, layout.VIEW_DIR) / "silhouette" /
                             f"{v:02d}.png"), cv2.IMREAD_UNCHANGED) > 0
        assert _iou(sil, ref > 0) >= 0.999
        depth = _stored_depth(tmp_path, key, v, rec)
        both = sil & (ref > 0)
        assert np.median(np.abs(depth[both] - ref[both])) <= 1e-4
        # The colour image (GL rasteriser) covers the same pixels: its alpha is anti-aliased,
        # so only edge pixels may differ.
        rgba = cv2.imread(str(layout.image_path(tmp_path, key, v)), cv2.IMREAD_UNCHANGED)
        assert rgba.shape == (224, 224, 4)
        assert _iou(rgba[..., 3] >= 128, sil) >= 0.97


@pytest.mark.parametrize("method", ["samples", "depth"])
def test_partial_points_lie_on_the_surface_and_are_visible(tmp_path, method):
    tasks = procedural_tasks([("chair", 1), ("lamp", 1)], seed=5)
    cfg = GenerateConfig(views=3, size=96, points=300, partial_method=method, seed=5)
    generate(tasks, tmp_path, cfg, progress=False, log=lambda m: None)
    for task in tasks:
        obj, meta = _object_and_views(tmp_path, task.key, task, seed=5)
        tri = obj.triangles
        partials = np.load(task.key.dir(tmp_path, layout.PARTIAL_DIR) / "partials.npy")
        assert partials.shape == (3, 300, 3)
        for v, rec in enumerate(meta["views"]):
            view = View.from_json(rec)
            pts = partials[v].astype(np.float64)
            assert point_triangle_distance(pts, tri).max() <= 1e-5
            c = view.center
            dist = np.linalg.norm(pts - c, axis=1)
            first = ray_triangle_hits(c, (pts - c) / dist[:, None], tri)
            # Nothing lies between the camera and any partial point.
            assert (first >= dist - 1e-4).all()
            assert 0 < rec["distinct_points"] <= 300


def test_partials_leave_out_the_hidden_side(small_tree):
    """Each partial misses a real share of the complete surface, and different views miss
    different parts."""
    for key in layout.complete_objects(small_tree):
        partials = np.load(key.dir(small_tree, layout.PARTIAL_DIR) / "partials.npy")
        complete = np.load(key.dir(small_tree, layout.GT_DIR) / "complete.npy")
        covered = []
        for p in partials:
            d = np.linalg.norm(complete[:, None] - p[None], axis=2).min(axis=1)
            covered.append(d < 0.05)
            assert 0.05 < (~covered[-1]).mean() < 0.95
        union = np.any(covered, axis=0).mean()
        assert union > max(c.mean() for c in covered)
