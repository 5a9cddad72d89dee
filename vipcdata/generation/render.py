"""Offscreen rendering (pyrender) of shaded RGBA views, and exact depth/silhouettes by ray casting.

Why two mechanisms: the GL framebuffer is multisampled, which gives anti-aliased colour edges but
makes its depth buffer disagree with the pixel-centre geometry at silhouettes. Depth maps and
silhouettes are therefore cast with Embree through the pixel centres (exact), while pyrender
draws the colour image.

Shading: one unlit ("flat") GL pass gives the albedo (material colours and textures, anti-aliased);
the light comes from the ray-cast face normal at each pixel centre:
``albedo * (ambient + diffuse * |n . l|)`` with a light fixed relative to the camera (above left of
it), two-sided because ShapeNet normals are not consistently oriented. Outline pixels whose centre
misses the object take the shading of a neighbour. An unlit pass costs a fraction of pyrender's
PBR shader on a software GL (docs/BENCHMARKS.md, "Data generation").

A GL context must be created inside the process that uses it (one made before a fork hangs the
children), so :class:`Renderer` is built lazily, per process.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from ..cameras import GL_TO_CV, View, pixel_rays, project
from ..geometry import RayCaster
from .meshes import Object3D

AMBIENT = 0.35
DIFFUSE = 0.65
LIGHT_CAMERA = np.array([-0.35, -0.55, -1.0]) / np.linalg.norm([-0.35, -0.55, -1.0])


def _import_pyrender():
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender

    return pyrender


class Renderer:
    """RGBA renderer for one process; call :meth:`set_object` then :meth:`rgba` per view."""

    def __init__(self, width: int, height: int):
        pyrender = _import_pyrender()
        self._pyrender = pyrender
        self.width, self.height = width, height
        try:
            self._gl = pyrender.OffscreenRenderer(width, height)
        except Exception as e:
            raise RuntimeError(
                f"could not create an offscreen GL context with PYOPENGL_PLATFORM="
                f"{os.environ.get('PYOPENGL_PLATFORM')!r} ({type(e).__name__}: {e}); "
                f"try PYOPENGL_PLATFORM=osmesa (apt-get install libosmesa6)") from None
        self._scene = None

    def set_object(self, obj: Object3D) -> None:
        scene = self._pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0])
        scene.add(self._pyrender.Mesh.from_trimesh(obj.parts, smooth=False))
        self._scene = scene

    def albedo(self, view: View) -> np.ndarray:
        """(H, W, 4) uint8 unlit colours, alpha = coverage (premultiplied by the GL resolve)."""
        pyrender = self._pyrender
        K = view.K
        cam = pyrender.IntrinsicsCamera(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=view.height - K[1, 2] - 0.5,
            znear=max(view.distance - 1.05, 1e-3), zfar=view.distance + 1.05)
        pose = np.eye(4)
        pose[:3, :3] = (GL_TO_CV @ view.R).T
        pose[:3, 3] = view.center
        cam_node = self._scene.add(cam, pose=pose)
        try:
            flags = pyrender.RenderFlags.RGBA | pyrender.RenderFlags.FLAT
            color, _ = self._gl.render(self._scene, flags=flags)
        finally:
            self._scene.remove_node(cam_node)
        return color

    def rgba(self, view: View, hit_face: np.ndarray, face_normals: np.ndarray) -> np.ndarray:
        """(H, W, 4) uint8 shaded image with a transparent background (straight alpha).

        Args:
            hit_face: (H, W) int64 face hit through each pixel centre, -1 for none
                (from :func:`raycast_depth`).
            face_normals: (F, 3) float unit normals of the object's faces.
        """
        albedo = self.albedo(view)
        light_world = view.R.T @ LIGHT_CAMERA
        shade = np.zeros(hit_face.shape, np.float32)
        hit = hit_face >= 0
        shade[hit] = AMBIENT + DIFFUSE * np.abs(face_normals[hit_face[hit]] @ light_world)
        covered = albedo[..., 3] > 0
        fringe = covered & ~hit
        if fringe.any():
            shade[fringe] = cv2.dilate(shade, np.ones((3, 3), np.uint8))[fringe]
            shade[fringe & (shade == 0)] = AMBIENT + DIFFUSE / 2
        out = np.zeros_like(albedo)
        alpha = albedo[covered, 3:].astype(np.float32)
        # Edge pixels hold coverage-weighted averages with the (zero) background: un-premultiply.
        rgb = albedo[covered, :3] / alpha * shade[covered][:, None]
        out[covered, :3] = np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
        out[covered, 3] = albedo[covered, 3]
        return out

    def close(self) -> None:
        self._gl.delete()


def raycast_depth(caster: RayCaster, view: View, vertices: np.ndarray):
    """Exact camera-z depth and hit triangle per pixel centre.

    Only pixels inside the projected bounding box of ``vertices`` (one pixel of margin) are cast.

    Returns:
        depth (H, W) float32 camera z (0 where the ray misses) and (H, W) int64 triangle index
        (-1 for background).
    """
    H, W = view.height, view.width
    uv, _ = project(vertices, view.K, view.R, view.t)
    u0, v0 = np.maximum(np.floor(uv.min(0)) - 1, 0).astype(int)
    u1, v1 = np.minimum(np.ceil(uv.max(0)) + 1, [W - 1, H - 1]).astype(int)
    depth = np.zeros((H, W), np.float32)
    prim = np.full((H, W), -1, np.int64)
    if u1 < u0 or v1 < v0:
        return depth, prim
    uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    origin, dirs, z_per_unit = pixel_rays(view.K, view.R, view.t, pix)
    t, hit = caster.first_hit(origin, dirs)
    ok = hit >= 0
    depth[vv.ravel()[ok], uu.ravel()[ok]] = (t[ok] * z_per_unit[ok]).astype(np.float32)
    prim[vv.ravel()[ok], uu.ravel()[ok]] = hit[ok]
    return depth, prim

