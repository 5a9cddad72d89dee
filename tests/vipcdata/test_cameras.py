import json
import math
import pickle

import cv2
import numpy as np
import pytest

from vipcdata import cameras, layout
from vipcdata.cameras import CameraSampling, make_view, project, reference_rotation
from vipcdata.images import decode_depth


def reference_loader_rotate(points, az_deg, el_deg):
    """The reference loader's transform, written out the way it applies it (row vectors)."""
    def rotation_y(p, t):
        c, s = math.cos(t), math.sin(t)
        return p @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]).T

    def rotation_x(p, t):
        c, s = math.cos(t), math.sin(t)
        return p @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T

    return rotation_x(rotation_y(points, math.pi - math.radians(az_deg)), math.radians(el_deg))


def test_reference_rotation_matches_reference_loader():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    for az, el in [(0, 25), (90, 30), (217.3, 27.1), (359.9, 25.0)]:
        np.testing.assert_allclose(cameras.to_view_frame(p, az, el),
                                   reference_loader_rotate(p, az, el), atol=1e-12)


def test_view_frame_is_the_camera_frame_on_plus_z():
    """In the view frame the camera sits on +z at distance d with R = diag(1, -1, -1)."""
    s = CameraSampling()
    for az, el, ratio in [(10, 25, 0.65), (200, 29, 0.9)]:
        v = make_view(az, el, ratio, s, 224, 224)
        R_view = v.R @ reference_rotation(az, el).T
        np.testing.assert_allclose(R_view, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
        center_view = reference_rotation(az, el) @ v.center
        np.testing.assert_allclose(center_view, [0, 0, v.distance], atol=1e-12)
        # Elevation puts the camera above the object (+y is up in the world).
        assert v.center[1] == pytest.approx(v.distance * math.sin(math.radians(el)))


def test_unit_sphere_fits_in_frame_at_every_extreme_view():
    s = CameraSampling()
    rng = np.random.default_rng(1)
    sphere = rng.normal(size=(20000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    for az in (0, 45, 133):
        for el in s.elevation_deg:
            v = make_view(az, el, s.distance_ratio[0], s, 224, 224)
            uv, z = project(sphere, v.K, v.R, v.t)
            assert (z > 0).all()
            assert uv.min() >= -0.5 and uv.max() <= 223.5
            # ...and it is not tiny: the margin is only 5 %.
            assert uv[:, 0].max() - uv[:, 0].min() > 0.85 * 224


def test_camera_in_frame_preserves_pixels():
    rng = np.random.default_rng(2)
    v = make_view(75, 27, 0.8, CameraSampling(), 224, 224)
    p = rng.uniform(-0.6, 0.6, size=(100, 3))
    rot = reference_rotation(120, 26)
    offset, scale = rng.normal(size=3) * 0.1, 0.7
    p_new = (p @ rot.T - offset) / scale
    R2, t2 = cameras.camera_in_frame(v.R, v.t, rot, offset, scale)
    uv, z = project(p, v.K, v.R, v.t)
    uv2, z2 = project(p_new, v.K, R2, t2)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, z / scale, atol=1e-12)


def test_metadata_line_round_trip():
    v = make_view(123.456, 26.5, 0.7, CameraSampling(), 224, 224)
    az, el, inplane, ratio, fov = cameras.parse_metadata_line(v.metadata_line())
    again = make_view(az, el, ratio, CameraSampling(fov_deg=fov), 224, 224)
    np.testing.assert_allclose(again.R, v.R, atol=1e-6)
    assert inplane == 0 and fov == pytest.approx(v.fov, abs=1e-6)
    with pytest.raises(ValueError):
        cameras.parse_metadata_line("1 2 3 4")
    with pytest.raises(ValueError):
        cameras.parse_metadata_line("1 2 nan 4 5")


def _grow(mask, pixels):
    out = mask.copy()
    for _ in range(pixels):
        step = out.copy()
        for shift in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            step |= np.roll(out, shift, axis=(0, 1))
        out = step
    return out


def test_gt_projects_inside_the_silhouette(small_tree):
    """World GT with the world camera and each view's .dat with the view-frame camera land on
    the same pixels, inside the silhouette."""
    for key in layout.complete_objects(small_tree):
        vdir = key.dir(small_tree, layout.VIEW_DIR)
        meta = json.loads((vdir / "cameras.json").read_text())
        complete = np.load(key.dir(small_tree, layout.GT_DIR) / "complete.npy").astype(float)
        for v, rec in enumerate(meta["views"]):
            sil = cv2.imread(str(vdir / "silhouette" / f"{v:02d}.png"), cv2.IMREAD_UNCHANGED) > 0
            K, R, t = (np.array(rec[k]) for k in ("K", "R", "t"))
            uv, _ = project(complete, K, R, t)
            gt_view = pickle.load(open(layout.gt_path(small_tree, key, v), "rb"))
            uv_view, _ = project(gt_view.astype(float), K, np.diag([1.0, -1, -1]),
                                 np.array([0, 0, rec["distance"]]))
            np.testing.assert_allclose(uv_view, uv, atol=1e-3)
            px = np.round(uv).astype(int)
            assert px.min() >= 0 and px.max() < rec["width"]
            # At 112 px thin parts fall between pixel centres and outline points round
            # outwards, so only most points hit the silhouette itself...
            assert sil[px[:, 1], px[:, 0]].mean() >= 0.75
            # ...and all but a handful hit it grown by two pixels.
            assert _grow(sil, 2)[px[:, 1], px[:, 0]].mean() >= 0.995, (key, v)


def test_visible_points_land_on_their_depth(small_tree):
    """Partial points (visible from their camera) project onto pixels whose depth is theirs."""
    for key in layout.complete_objects(small_tree):
        vdir = key.dir(small_tree, layout.VIEW_DIR)
        meta = json.loads((vdir / "cameras.json").read_text())
        for v, rec in enumerate(meta["views"]):
            partial = layout.read_dat(layout.partial_path(small_tree, key, v)).astype(float)
            # The .dat frame is the view frame: the camera there is diag(1,-1,-1), (0,0,d).
            uv, z = project(partial, np.array(rec["K"]), np.diag([1.0, -1, -1]),
                            np.array([0, 0, rec["distance"]]))
            code = cv2.imread(str(vdir / "depth" / f"{v:02d}.png"), cv2.IMREAD_UNCHANGED)
            depth = decode_depth(code, rec["depth_near"], rec["depth_far"])
            px = np.round(uv).astype(int)
            d = depth[px[:, 1], px[:, 0]]
            hit = d > 0
            assert hit.mean() > 0.8
            # Rounding to the pixel centre moves up to half a pixel along a slanted surface:
            # allow one pixel's footprint (z / f); a wrong frame or camera is off by far more.
            footprint = rec["distance"] / rec["K"][0][0]
            assert np.median(np.abs(d[hit] - z[hit])) < footprint


def test_view_frames_are_consistent_with_each_other(small_tree):
    """Undoing view a's rotation and applying view b's maps GT_a onto GT_b."""
    key = layout.complete_objects(small_tree)[0]
    rows = layout.read_rendering_metadata(layout.rendering_dir(small_tree, key) /
                                          "rendering_metadata.txt")
    gts = [layout.read_dat(layout.gt_path(small_tree, key, v)) for v in range(len(rows))]
    for a in range(len(rows)):
        for b in range(len(rows)):
            world = gts[a].astype(np.float64) @ reference_rotation(rows[a][0], rows[a][1])
            np.testing.assert_allclose(cameras.to_view_frame(world, rows[b][0], rows[b][1]),
                                       gts[b], atol=2e-6)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_scale_intrinsics_matches_resized_pixels(kind):
    """A point's pixel in the resized image is s (u + 0.5) - 0.5 of its pixel in the original,
    per axis; the same function serves numpy (loaders) and torch (the rendering loss)."""
    import torch

    K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])  # 32 x 24 image
    X = np.array([[0.1, -0.2, 1.5], [0.3, 0.1, 2.0]])

    def pixels(K):
        p = X @ np.asarray(K, np.float64).T
        return p[:, :2] / p[:, 2:]

    K_in = torch.tensor(K)[None] if kind == "torch" else K
    K2 = cameras.scale_intrinsics(K_in, 0.5, 2.0)  # 32 x 24 -> 16 x 48
    assert type(K2) is type(K_in) and K2.shape == K_in.shape
    K2 = K2[0].numpy() if kind == "torch" else K2
    uv, uv2 = pixels(K), pixels(K2)
    np.testing.assert_allclose(uv2[:, 0], 0.5 * (uv[:, 0] + 0.5) - 0.5, rtol=0, atol=1e-12)
    np.testing.assert_allclose(uv2[:, 1], 2.0 * (uv[:, 1] + 0.5) - 0.5, rtol=0, atol=1e-12)
    assert K2[0, 2] == pytest.approx(7.5) and K2[1, 2] == pytest.approx(23.5)  # new centres
    assert np.array_equal(cameras.scale_intrinsics(K, 2.0), cameras.scale_intrinsics(K, 2.0, 2.0))
    assert K[0, 0] == 30.0  # the input is not modified


def test_backproject_inverts_project_and_matches_a_pixel_loop():
    rng = np.random.default_rng(4)
    K = np.array([[52.0, 0.7, 31.5], [0.0, 49.0, 22.0], [0.0, 0.0, 1.0]])  # with skew
    depth = rng.uniform(1.0, 3.0, (40, 60))
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[3, 4] = np.nan
    mask = rng.random(depth.shape) < 0.8
    got = cameras.backproject(depth, K, mask)
    want = []
    for v in range(depth.shape[0]):  # solve K [x, y, 1] z = [u, v, 1] z pixel by pixel
        for u in range(depth.shape[1]):
            if mask[v, u] and np.isfinite(depth[v, u]) and depth[v, u] > 0:
                want.append(np.linalg.solve(K, [u, v, 1.0]) * depth[v, u])
    np.testing.assert_allclose(got, np.array(want), rtol=0, atol=1e-12)
    K0 = K.copy()
    K0[0, 1] = 0.0  # project() models no skew: round trip without it
    pts = cameras.backproject(depth, K0)
    uv, z = project(pts, K0, np.eye(3), np.zeros(3))
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    np.testing.assert_allclose(uv, np.stack([u, v], axis=1), atol=1e-9)
    np.testing.assert_allclose(z, depth[v, u], atol=1e-12)
