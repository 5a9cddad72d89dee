"""The decoded object sample: its arrays as read, its images, silhouettes and depth maps
decoded view by view when asked for (:class:`ObjectSample`)."""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from ..images import decode_depth
from .errors import SampleError
from .payloads import check_png_header, decode_png, from_planes, png_pixels, png_rows, to_planes
from .schema import depth_field, image_field, silhouette_field


@dataclass
class ObjectSample:
    """One decoded object sample; images and silhouettes stay PNG bytes until decoded.

    Attributes:
        key: the sample key. meta: the ``meta.json`` dict (see docs/FORMAT.md).
        partial: (sum N_v, 3) float32, every view's partial (view v's frame) one after another
            (an array, or an h5py dataset read view by view).
        gt: (sum P_v, 3) float32, likewise for the complete clouds.
        metadata: (V, 5) float64 rows az, el, inplane, distance ratio, fov (degrees).
        K, R, t: (V, 3, 3), (V, 3, 3), (V, 3) float64 world->camera, or None (public release:
            derived at load time, see :class:`vipcdata.storage.tree.ReleaseCameras`).
        images: V PNG payloads (the planar crops of schema 4, or plain S x S RGB(A) PNGs of
            schema 5), or V (C, S, S) uint8 RGB(A) planes (raw samples).
        silhouettes: V PNG payloads (uint8 0/255), V (S, ceil(S / 8)) bit-packed uint8 rows
            (raw samples), or None.
        source: where the sample came from (shard URL or HDF5 path), for error messages.
        depths: V 16-bit PNG payloads of the depth codes (``vipc shard --depth``), or None.
        depth_K: (V, 3, 3) float64 intrinsics of the depth maps when their size is not the
            images' (else None: ``K`` is theirs).
    """

    key: str
    meta: dict
    partial: np.ndarray
    gt: np.ndarray
    metadata: np.ndarray
    K: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    images: list
    silhouettes: list | None
    source: str = ""
    depths: list | None = None
    depth_K: np.ndarray | None = None
    _offsets: dict = field(default_factory=dict, repr=False)

    @property
    def views(self) -> int:
        return int(self.meta["views"])

    @property
    def raw(self) -> bool:
        """Images and silhouettes are arrays (``image_format`` raw), not PNG payloads."""
        return self.meta.get("image_format", "png") == "raw"

    @property
    def standard(self) -> bool:
        """Images are plain per-view RGB(A) PNGs (``image_layout`` standard, schema 5)."""
        return self.meta.get("image_layout", "planar") == "standard"

    @property
    def listed_views(self) -> list[int]:
        return list(self.meta["listed_views"])

    @property
    def synset(self) -> str:
        return self.meta["synset"]

    @property
    def model(self) -> str:
        return self.meta["model"]

    def _slice(self, name: str, v: int) -> np.ndarray:
        if name not in self._offsets:
            self._offsets[name] = np.concatenate([[0], np.cumsum(self.meta[f"{name}_counts"])])
        off = self._offsets[name]
        arr = self.partial if name == "partial" else self.gt
        return arr[off[v]:off[v + 1]]

    def partial_view(self, v: int) -> np.ndarray:
        """(N_v, 3) float32 partial seen from view v, in view v's frame."""
        return self._slice("partial", v)

    def gt_view(self, v: int) -> np.ndarray:
        """(P_v, 3) float32 complete cloud in view v's frame."""
        return self._slice("gt", v)

    def image(self, v: int) -> np.ndarray:
        """(S, S, 3|4) uint8 BGR(A) image of view v (cv2 order, straight alpha)."""
        return from_planes(self.planes(v))

    def planes(self, v: int) -> np.ndarray:
        """(3|4, S, S) uint8 RGB(A) planes of view v (straight alpha; for raw samples the
        stored, read-only array: no decoding, no copy)."""
        crop, (y0, x0) = self.plane_crop(v)
        size = int(self.meta["image_size"])
        if crop.shape[1:] == (size, size):
            return crop
        out = np.zeros((crop.shape[0], size, size), np.uint8)
        out[:, y0:y0 + crop.shape[1], x0:x0 + crop.shape[2]] = crop
        return out

    def plane_crop(self, v: int) -> tuple[np.ndarray, tuple[int, int]]:
        """View v's RGB(A) planes inside the box outside which every value is 0, as stored:
        (3|4, h, w) uint8 and the box's corner (y0, x0) (raw and standard samples: the whole
        image)."""
        if self.raw:
            return self.images[v], (0, 0)
        what = f"{self.source}: {self.key}.{image_field(v)}"
        if self.standard:
            img = decode_png(self.images[v], what)
            size, c = int(self.meta["image_size"]), int(self.meta["image_channels"])
            if img.shape != (size, size, c) or img.dtype != np.uint8:
                raise SampleError(f"{what}: PNG is {img.shape} {img.dtype}, expected "
                                  f"{(size, size, c)} uint8")
            return to_planes(img), (0, 0)
        y0, x0, h, w = self.meta["image_boxes"][v]
        c = int(self.meta["image_channels"])
        crop = png_pixels(self.images[v], what, bilevel=False, shape=(c * h, w))
        if crop.shape != (c * h, w):
            raise SampleError(f"{what}: PNG is {crop.shape}, its box needs {(c * h, w)}")
        return crop.reshape(c, h, w), (y0, x0)

    def silhouette(self, v: int) -> np.ndarray | None:
        """(S, S) uint8 0/255 silhouette of view v, or None when the tree had none."""
        bits = self.silhouette_bits(v)
        if bits is None:
            return None
        return np.unpackbits(bits, axis=-1, count=int(self.meta["image_size"])) * np.uint8(255)

    def silhouette_bits(self, v: int) -> np.ndarray | None:
        """(S, ceil(S / 8)) uint8 ``np.packbits`` rows of view v's silhouette (raw samples:
        the stored array; PNG ones: the bilevel PNG's scanlines), or None when the tree had
        none."""
        if self.silhouettes is None:
            return None
        if self.raw:
            return self.silhouettes[v]
        what = f"{self.source}: {self.key}.{silhouette_field(v)}"
        size = int(self.meta["image_size"])
        bits = png_pixels(self.silhouettes[v], what, bilevel=True, shape=(size, size))
        if bits.shape != (size, -(-size // 8)):
            raise SampleError(f"{what}: silhouette is {bits.shape} packed, expected "
                              f"{(size, -(-size // 8))}")
        return bits

    @property
    def has_depth(self) -> bool:
        return self.depths is not None

    def depth_codes(self, v: int) -> tuple[np.ndarray, tuple[int, int]]:
        """View v's uint16 depth codes (:func:`vipcdata.images.encode_depth` with
        :meth:`depth_range`) inside the box outside which they are 0, as stored: (h, w) and
        the box's corner (y0, x0) in the (D, D) map."""
        what = f"{self.source}: {self.key}.{depth_field(v)}"
        if self.depths is None:
            raise SampleError(f"{self.source}: sample {self.key} has no depth maps (re-shard "
                              f"the tree with `vipc shard --depth`)")
        y0, x0, h, w = self.meta["depth_boxes"][v]
        check_png_header(self.depths[v], what, (h, w))
        try:
            code = png_rows(self.depths[v])
        except (ValueError, zlib.error) as e:
            raise SampleError(f"{what}: corrupt PNG ({e})") from None
        if code is None or code.dtype != np.uint16:
            code = decode_png(self.depths[v], what)
        if code.shape != (h, w) or code.dtype != np.uint16:
            raise SampleError(f"{what}: PNG is {code.shape} {code.dtype}, its box needs "
                              f"{(h, w)} uint16")
        return code, (y0, x0)

    def depth_range(self, v: int) -> tuple[float, float]:
        """(depth_near, depth_far) of view v's codes."""
        near, far = self.meta["depth_range"][v]
        return near, far

    def depth_camera(self, v: int) -> np.ndarray:
        """(3, 3) float64 intrinsics of view v's depth map (its world -> camera R, t are
        ``R[v]``, ``t[v]``)."""
        return self.K[v] if self.depth_K is None else self.depth_K[v]

    def depth(self, v: int) -> np.ndarray:
        """(D, D) float32 camera z of view v (object units), 0 where there is no surface."""
        code, (y0, x0) = self.depth_codes(v)
        size = int(self.meta["depth_size"])
        full = np.zeros((size, size), np.uint16)
        full[y0:y0 + code.shape[0], x0:x0 + code.shape[1]] = code
        return decode_depth(full, *self.depth_range(v))
