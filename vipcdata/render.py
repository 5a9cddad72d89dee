"""Offscreen rendering (pyrender) of shaded RGBA views, and exact depth/silhouettes by ray casting.

Why two mechanisms: the GL framebuffer is multisampled, which gives anti-aliased colour edges but
makes its depth buffer disagree with the pixel-centre geometry at silhouettes. Depth maps and
silhouettes are therefore cast with Embree through the pixel centres (exact), while pyrender
draws the colour image.

Shading: two unlit ("flat") GL passes, one for the albedo (material colours and textures), one for
the face normals encoded as colours; the image is ``albedo * (ambient + diffuse * |n . l|)`` with a
light fixed relative to the camera (above left of it), two-sided because ShapeNet normals are not
consistently oriented. Unlit passes are ~4x cheaper than pyrender's PBR shader on a software GL.

A GL context must be created inside the process that uses it (one made before a fork hangs the
children), so :class:`Renderer` is built lazily, per process.
"""

from __future__ import annotations

import os

import numpy as np

from .cameras import View, pixel_rays, project
from .geometry import RayCaster
from .meshes import Object3D

AMBIENT = 0.35
DIFFUSE = 0.65
LIGHT_CAMERA = np.array([-0.35, -0.55, -1.0]) / np.linalg.norm([-0.35, -0.55, -1.0])
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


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
        self._albedo_scene = None
        self._normal_scene = None

    def set_object(self, obj: Object3D) -> None:
        pyrender = self._pyrender
        albedo = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0])
        albedo.add(pyrender.Mesh.from_trimesh(obj.parts, smooth=False))
        tri = obj.triangles
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        colors = np.concatenate([(normals + 1.0) / 2.0, np.ones((len(normals), 1))], axis=1)
        prim = pyrender.Primitive(positions=tri.reshape(-1, 3).astype(np.float32),
                                  color_0=np.repeat(colors, 3, axis=0).astype(np.float32),
                                  mode=pyrender.constants.GLTF.TRIANGLES)
        normal = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0])
        normal.add(pyrender.Mesh([prim]))
        self._albedo_scene, self._normal_scene = albedo, normal

    def _render_flat(self, scene, view: View) -> np.ndarray:
        pyrender = self._pyrender
        K = view.K
        cam = pyrender.IntrinsicsCamera(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=view.height - K[1, 2] - 0.5,
            znear=max(view.distance - 1.05, 1e-3), zfar=view.distance + 1.05)
        R_gl = _GL_TO_CV @ view.R
        pose = np.eye(4)
        pose[:3, :3] = R_gl.T
        pose[:3, 3] = view.center
        node = scene.add(cam, pose=pose)
        try:
            flags = pyrender.RenderFlags.RGBA | pyrender.RenderFlags.FLAT
            color, _ = self._gl.render(scene, flags=flags)
        finally:
            scene.remove_node(node)
        return color.astype(np.float32) / 255.0

    def rgba(self, view: View) -> np.ndarray:
        """(H, W, 4) uint8 shaded image with a transparent background (straight alpha)."""
        albedo = self._render_flat(self._albedo_scene, view)
        normal = self._render_flat(self._normal_scene, view)
        alpha = albedo[..., 3:]
        # Edge pixels hold coverage-weighted averages with the (zero) background: un-premultiply.
        safe = np.maximum(alpha, 1e-6)
        n = 2.0 * normal[..., :3] / np.maximum(normal[..., 3:], 1e-6) - 1.0
        light_world = view.R.T @ LIGHT_CAMERA
        shade = AMBIENT + DIFFUSE * np.abs(n @ light_world) / np.maximum(
            np.linalg.norm(n, axis=-1), 1e-6)
        rgb = np.clip(albedo[..., :3] / safe * shade[..., None], 0.0, 1.0)
        out = np.concatenate([rgb, alpha], axis=-1)
        return np.round(out * 255.0).astype(np.uint8)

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

