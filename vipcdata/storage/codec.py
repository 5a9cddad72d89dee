"""The object sample: one ShapeNet-ViPC object with all its views, as bytes and back.

A sample is what one WebDataset tar sample (or one HDF5 object group) holds: every view's partial
and complete cloud, image, silhouette (when the tree has them), the 5-column metadata, the camera
(when the tree has ``cameras.json``), ids and category. Field names are the tar member suffixes
(``<key>.<field>``), payloads are ``.npy`` (no pickles), ``.png`` and ``.json``; docs/FORMAT.md
("Object samples") is the contract. :func:`encode_object` makes the fields of a
:class:`vipcdata.storage.tree.TreeObject`; :func:`decode_sample` turns fields back into an
:class:`ObjectSample` whose images stay PNG bytes until a view is asked for.
"""

from __future__ import annotations

import functools
import io
import json
import math
import urllib.parse
import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..images import decode_depth
from .errors import shown

SCHEMA_VERSION = 4  # PNG planes (the default, ``vipc shard --image-format png``)
RAW_SCHEMA_VERSION = 3  # raw image planes (``--image-format raw``): older readers refuse it
STANDARD_SCHEMA_VERSION = 5  # plain per-view RGB(A) PNGs (``--image-layout standard``)
SCHEMA_VERSIONS = (SCHEMA_VERSION, RAW_SCHEMA_VERSION, STANDARD_SCHEMA_VERSION)
RESHARD = "re-run `vipc shard` to write schema 4"
RETIRED_SCHEMAS = {1: f"PNG images in BGR(A) pixel order; {RESHARD}",
                   2: "raw images in (V, S, S, C) BGR(A) pixel order; re-run "
                      "`vipc shard --image-format raw` to write schema 3"}
IMAGE_FORMATS = ("png", "raw")
# How a PNG sample stores a view's image: ``planar`` (the default: the RGB(A) planes cropped to
# their nonzero box, stacked in one greyscale PNG, the loaders' fast path) or ``standard`` (one
# plain S x S RGB(A) PNG that any viewer and WebDataset's own decoders read as the image).
IMAGE_LAYOUTS = ("planar", "standard")
RAW_IMAGES = "images.npy"  # (V, C, S, S) uint8 RGB(A) planes, straight alpha
RAW_SILHOUETTES = "silhouettes.npy"  # (V, S, ceil(S / 8)) uint8: np.packbits of {0, 1} rows
# Decoding is the loaders' largest cost. A view's image is stored as its RGB(A) planes, cropped
# to the box outside which every value is 0, as one greyscale PNG (C h, w): decoding yields the
# batch's plane layout with no pixel shuffle, and inflates only the object's box, not the empty
# background around it. Unfiltered rows let :func:`png_rows` read the scanlines straight out of
# zlib (libpng's per-row work and copies skipped; row filters cost more to undo than they
# save); zlib level 6 inflates faster than level 1 (fewer literals) at more encoding time
# (docs/BENCHMARKS.md). Bilevel silhouettes come out of it as the transport's packed bits.
PNG_IMAGE = [cv2.IMWRITE_PNG_COMPRESSION, 6, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
PNG_MASK = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
            cv2.IMWRITE_PNG_BILEVEL, 1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ARRAY_FIELDS = ("partial.npy", "gt.npy", "metadata.npy")
CAMERA_FIELDS = ("K.npy", "R.npy", "t.npy")
DEPTH_K = "depth_K.npy"  # with depth maps of another size than the images


class SampleError(ValueError):
    """A sample lacks a field or holds an undecodable payload (message names both)."""


# A sample may come from anyone: meta.json's numbers are held to these bounds before any is
# used (far above ShapeNet-ViPC's 24 views, 3,500 points and 224 px), so that no field can make
# a reader allocate more than a legitimate sample would.
MAX_VIEWS = 1024
MAX_POINTS = 1 << 20  # per view and cloud
MAX_IMAGE_SIZE = 4096


def _int_in(value, low: int, high: int) -> bool:
    return type(value) is int and low <= value <= high


def _name_ok(value) -> bool:
    """A name a message or a contact sheet may print: a short string without control
    characters."""
    return isinstance(value, str) and 0 < len(value) <= 256 and value.isprintable()


def _boxes_ok(boxes, views: int, size: int) -> bool:
    """``views`` boxes [y0, x0, h, w] of at least 1 x 1 inside a ``size`` square."""
    return isinstance(boxes, list) and len(boxes) == views and all(
        isinstance(b, list) and len(b) == 4 and all(type(x) is int for x in b)
        and b[0] >= 0 and b[1] >= 0 and b[2] >= 1 and b[3] >= 1
        and b[0] + b[2] <= size and b[1] + b[3] <= size for b in boxes)


def check_meta(meta, where: str) -> None:
    """Refuse a ``meta.json`` whose fields are not what :func:`encode_object` writes, or whose
    numbers pass the bounds above (``where`` names the sample).

    Raises:
        SampleError: one line naming the sample and the field.
    """
    if not isinstance(meta, dict):
        raise SampleError(f"{where}: meta.json is not an object")
    views = meta.get("views")
    size = meta.get("image_size")
    checks = [
        ("views", _int_in(views, 1, MAX_VIEWS)),
        ("synset", _name_ok(meta.get("synset"))),
        ("model", _name_ok(meta.get("model"))),
        ("category", _name_ok(meta.get("category"))),
        ("image_size", _int_in(size, 1, MAX_IMAGE_SIZE)),
        ("image_channels", meta.get("image_channels") in (3, 4)
         and type(meta.get("image_channels")) is int),
        ("image_format", meta.get("image_format", "png") in IMAGE_FORMATS),
        ("image_layout", meta.get("image_layout", "planar") in IMAGE_LAYOUTS),
        ("silhouettes", isinstance(meta.get("silhouettes"), bool)),
        ("cameras", isinstance(meta.get("cameras"), str)),
        ("source_image_size", _int_in(meta.get("source_image_size"), 1, MAX_IMAGE_SIZE)),
    ]
    for name, ok in checks:
        if not ok:
            raise SampleError(f"{where}: meta.json {name} is {shown(meta.get(name))}")
    for name in ("partial_counts", "gt_counts"):
        counts = meta.get(name)
        if not (isinstance(counts, list) and len(counts) == views
                and all(_int_in(n, 1, MAX_POINTS) for n in counts)):
            raise SampleError(f"{where}: meta.json {name} is not {views} counts in "
                              f"[1, {MAX_POINTS}]")
    listed = meta.get("listed_views")
    if not (isinstance(listed, list) and all(_int_in(v, 0, views - 1) for v in listed)):
        raise SampleError(f"{where}: meta.json listed_views is not a list of views below {views}")
    planar = meta.get("image_format", "png") == "png" and meta.get("image_layout") != "standard"
    if planar and not _boxes_ok(meta.get("image_boxes"), views, size):
        raise SampleError(f"{where}: meta.json image_boxes are not {views} boxes inside "
                          f"{size} x {size}")
    if "depth_boxes" in meta:
        dsize = meta.get("depth_size")
        ranges = meta.get("depth_range")
        if not (_int_in(dsize, 1, MAX_IMAGE_SIZE) and _boxes_ok(meta["depth_boxes"], views, dsize)
                and type(meta.get("generation_seed")) is int
                and isinstance(ranges, list) and len(ranges) == views
                and all(isinstance(r, list) and len(r) == 2
                        and all(type(x) in (int, float) and math.isfinite(x) for x in r)
                        for r in ranges)):
            raise SampleError(f"{where}: meta.json depth fields (depth_boxes, depth_size, "
                              f"depth_range, generation_seed) disagree or pass their bounds")


def _escape(s: str, chars: str) -> str:
    s = s.replace("%", "%25")
    for c in chars:
        s = s.replace(c, f"%{ord(c):02X}")
    return s


def sample_key(synset: str, model: str) -> str:
    """A dot-free, slash-free, reversible key ``<synset>_<model>``: WebDataset splits member
    names at the first dot, and the synset part escapes ``_`` too, so custom category names
    with underscores split back correctly (:func:`key_synset`)."""
    return f"{_escape(synset, './_')}_{_escape(model, './')}"


def key_synset(key: str) -> str:
    """The synset (category folder) of a :func:`sample_key`."""
    return urllib.parse.unquote(key.split("_", 1)[0])


def image_field(view: int) -> str:
    return f"image_{view:02d}.png"


def silhouette_field(view: int) -> str:
    return f"silhouette_{view:02d}.png"


def depth_field(view: int) -> str:
    return f"depth_{view:02d}.png"


def npy_bytes(arr: np.ndarray) -> bytes:
    """Deterministic ``.npy`` bytes (no pickles)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def npy_array(data) -> np.ndarray:
    """Parse ``.npy`` bytes (or a memoryview) without a copy (read-only view into ``data``)."""
    head = bytes(data[:12])
    hlen = int.from_bytes(head[8:10], "little") + 10 if head[6:7] == b"\x01" else \
        int.from_bytes(head[8:12], "little") + 12
    shape, fortran, dtype = _npy_header(bytes(data[:hlen]))
    arr = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=hlen)
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


@functools.lru_cache(maxsize=4096)
def _npy_header(header: bytes):
    """(shape, fortran, dtype) of a ``.npy`` header. Cached: numpy parses it with
    ``ast.literal_eval``, slow next to reading the array, and a shard's headers repeat from
    sample to sample."""
    buf = io.BytesIO(header)
    version = np.lib.format.read_magic(buf)
    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                   else np.lib.format.read_array_header_2_0)
    shape, fortran, dtype = read_header(buf)
    if dtype.hasobject:
        raise ValueError("object arrays are not allowed")
    if buf.tell() != len(header):
        raise ValueError("malformed .npy header")
    return shape, fortran, dtype


def png_bytes(image: np.ndarray, mask: bool = False) -> bytes:
    """PNG of an (H, W) or (H, W, 3|4) uint8 array in cv2 channel order (BGR / BGRA); ``mask``:
    a bilevel PNG of a 0/255 array."""
    ok, buf = cv2.imencode(".png", image, PNG_MASK if mask else PNG_IMAGE)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def png_rows(data) -> np.ndarray | None:
    """The scanlines of a greyscale, non-interlaced PNG whose rows are all unfiltered (how
    :func:`png_bytes` writes), straight out of zlib: (H, W) uint8 for 8-bit, (H, W) uint16 for
    16-bit, (H, ceil(W / 8)) ``np.packbits`` rows for 1-bit. None for any other PNG (decode it
    with cv2 instead).

    Raises:
        zlib.error: corrupt compressed data (zlib's checksum), ValueError: truncated chunks.
    """
    view = memoryview(data)
    if bytes(view[:8]) != PNG_SIGNATURE or bytes(view[12:16]) != b"IHDR":
        return None
    width, height = int.from_bytes(view[16:20], "big"), int.from_bytes(view[20:24], "big")
    depth, colour, interlace = view[24], view[25], view[28]
    if colour != 0 or depth not in (1, 8, 16) or interlace:
        return None
    pos, idat = 33, []
    while pos + 8 <= len(view):
        n = int.from_bytes(view[pos:pos + 4], "big")
        kind = bytes(view[pos + 4:pos + 8])
        if pos + 12 + n > len(view):
            raise ValueError("truncated PNG chunk")
        if kind == b"IDAT":
            idat.append(view[pos + 8:pos + 8 + n])
        elif kind == b"IEND":
            break
        pos += 12 + n
    stride = (width * depth + 7) // 8 + 1  # a filter-type byte, then the row
    inflate, want, parts, got = zlib.decompressobj(), height * stride, [], 0
    for chunk in idat:  # never more than the header's size plus one byte (a zlib bomb stops)
        parts.append(inflate.decompress(chunk, want + 1 - got))
        got += len(parts[-1])
        if got > want:  # (a max_length of 0 would mean no limit)
            break
    raw = parts[0] if len(parts) == 1 else b"".join(parts)  # one chunk: no copy
    if not inflate.eof or len(raw) != want:
        raise ValueError("PNG image data is truncated or has the wrong size")
    rows = np.frombuffer(raw, np.uint8).reshape(height, stride)
    if rows[:, 0].any():
        return None
    return rows[:, 1:].view(">u2").astype(np.uint16) if depth == 16 else rows[:, 1:]


def nonzero_box(planes: np.ndarray) -> tuple[int, int, int, int]:
    """(y0, x0, h, w) of the smallest box of (C, S, S) planes outside which every value is 0
    (at least 1 x 1, so an empty image still has a PNG)."""
    rows = np.flatnonzero(planes.any(axis=(0, 2)))
    cols = np.flatnonzero(planes.any(axis=(0, 1)))
    if not len(rows):
        return 0, 0, 1, 1
    return int(rows[0]), int(cols[0]), int(rows[-1] - rows[0] + 1), int(cols[-1] - cols[0] + 1)


def plane_png(planes: np.ndarray) -> tuple[bytes, list[int]]:
    """(C, S, S) uint8 planes -> (PNG of the nonzero box's planes stacked, (C h, w); the box
    [y0, x0, h, w])."""
    y0, x0, h, w = nonzero_box(planes)
    crop = planes[:, y0:y0 + h, x0:x0 + w].reshape(-1, w)
    return png_bytes(np.ascontiguousarray(crop)), [y0, x0, h, w]


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return len(data).to_bytes(4, "big") + kind + data + \
        zlib.crc32(kind + data).to_bytes(4, "big")


def depth_png(code: np.ndarray) -> tuple[bytes, list[int]]:
    """(D, D) uint16 depth codes -> (16-bit greyscale PNG of their nonzero box, the box [y0, x0,
    h, w]): unfiltered rows in one IDAT chunk, deflated at level 0 (stored blocks).

    zlib would shrink the codes, but their low bytes are noise, so inflating them is Huffman
    decoding of every byte, a large share of the loader's time per pair for the sensor, whatever
    the level or PNG filter (docs/BENCHMARKS.md).
    Stored blocks in one chunk read as one copy (cv2 writes 8 KB chunks)."""
    y0, x0, h, w = nonzero_box(code[None])
    crop = code[y0:y0 + h, x0:x0 + w].astype(">u2")
    rows = np.zeros((h, 1 + 2 * w), np.uint8)  # filter byte 0 (none), then the row
    rows[:, 1:] = crop.view(np.uint8).reshape(h, 2 * w)
    header = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    data = (PNG_SIGNATURE + _png_chunk(b"IHDR", header)
            + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 0)) + _png_chunk(b"IEND", b""))
    return data, [y0, x0, h, w]


def to_planes(image: np.ndarray) -> np.ndarray:
    """(S, S, 3|4) uint8 BGR(A) (cv2 order) -> new (3|4, S, S) RGB(A) planes."""
    c = image.shape[2]
    out = np.empty((c,) + image.shape[:2], np.uint8)
    pairs = [2, 0, 1, 1, 0, 2, 3, 3][:2 * c]  # (source channel, plane) pairs
    cv2.mixChannels([np.ascontiguousarray(image)], list(out), pairs)  # faster than numpy's copy
    return out


def from_planes(planes: np.ndarray) -> np.ndarray:
    """(3|4, S, S) uint8 RGB(A) planes -> new (S, S, 3|4) BGR(A) (cv2 order)."""
    order = [2, 1, 0, 3][:planes.shape[0]]
    return np.ascontiguousarray(planes[order].transpose(1, 2, 0))


def decode_png(data, what: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SampleError(f"{what}: undecodable PNG")
    return img


def encode_object(obj, image_format: str = "png", generation_seed: int | None = None,
                  image_layout: str = "planar") -> list[tuple[str, bytes]]:
    """Fields of one object sample in a fixed order (tar member order).

    Args:
        obj: a :class:`vipcdata.storage.tree.TreeObject`; with depth maps (``obj.depth``) the
            sample holds them (``vipc shard --depth``, docs/FORMAT.md).
        image_format: ``png`` (schema 4: per view one greyscale PNG of its RGB(A) planes cropped
            to their nonzero box, the boxes in ``meta["image_boxes"]``, and a bilevel PNG
            silhouette) or ``raw`` (schema 3: all views' RGB(A) planes in one uint8
            ``images.npy``, silhouettes bit-packed in ``silhouettes.npy``; several times the
            bytes (docs/BENCHMARKS.md), no decoding at load time).
        generation_seed: the tree's ``vipc generate --seed``, recorded with depth maps (the
            seed of its sensor streams, :func:`vipcdata.sensors.sensor_key`).
        image_layout: with ``png``: ``planar`` (schema 4, above) or ``standard`` (schema 5: per
            view a plain S x S RGB(A) PNG, straight alpha, ``meta["image_layout"]`` says so).
    Returns:
        [(field, payload)], ``meta.json`` first, then arrays, cameras, images, silhouettes,
        depth maps.
    """
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
    if image_layout not in IMAGE_LAYOUTS:
        raise ValueError(f"image_layout must be one of {IMAGE_LAYOUTS}, got {image_layout!r}")
    raw = image_format == "raw"
    standard = image_layout == "standard"
    if raw and standard:
        raise ValueError("image_layout 'standard' is for PNG images (image_format 'png')")
    views = len(obj.images)
    meta = {
        "schema_version": RAW_SCHEMA_VERSION if raw else
        STANDARD_SCHEMA_VERSION if standard else SCHEMA_VERSION,
        "synset": obj.key.synset, "model": obj.key.model,
        "category": obj.category, "views": views, "listed_views": list(obj.listed_views),
        "partial_counts": [len(p) for p in obj.partials], "gt_counts": [len(g) for g in obj.gts],
        "image_size": int(obj.images[0].shape[0]),
        "image_channels": int(obj.images[0].shape[2]),
        "source_image_size": int(obj.source_image_size), "cameras": obj.camera_source,
        "silhouettes": obj.silhouettes is not None,
    }
    if raw:
        meta["image_format"] = "raw"
    elif standard:
        meta["image_layout"] = "standard"
        encoded = [(png_bytes(img), None) for img in obj.images]  # cv2 order: an RGB(A) PNG
    else:
        encoded = [plane_png(to_planes(img)) for img in obj.images]
        meta["image_boxes"] = [box for _, box in encoded]
    depths = None
    if obj.depth is not None:
        if generation_seed is None:
            raise ValueError("depth maps are stored with the tree's generation seed")
        depths = [depth_png(code) for code in obj.depth]
        meta.update(depth_boxes=[box for _, box in depths], depth_range=[
            [float(near), float(far)] for near, far in obj.depth_range],
            depth_size=int(obj.depth[0].shape[0]), generation_seed=int(generation_seed))
    fields = [("meta.json", json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()),
              ("partial.npy", npy_bytes(np.concatenate(obj.partials).astype(np.float32))),
              ("gt.npy", npy_bytes(np.concatenate(obj.gts).astype(np.float32))),
              ("metadata.npy", npy_bytes(obj.metadata.astype(np.float64)))]
    if obj.K is not None:
        fields += [("K.npy", npy_bytes(obj.K)), ("R.npy", npy_bytes(obj.R)),
                   ("t.npy", npy_bytes(obj.t))]
    if depths is not None and meta["depth_size"] != meta["image_size"]:
        fields.append((DEPTH_K, npy_bytes(obj.depth_K)))
    if raw:
        fields.append((RAW_IMAGES, npy_bytes(np.stack([to_planes(i) for i in obj.images]))))
        if obj.silhouettes is not None:
            fields.append((RAW_SILHOUETTES, npy_bytes(np.packbits(
                np.stack(obj.silhouettes) > 127, axis=-1))))
    else:
        fields += [(image_field(v), png) for v, (png, _) in enumerate(encoded)]
        if obj.silhouettes is not None:
            fields += [(silhouette_field(v), png_bytes(obj.silhouettes[v], mask=True))
                       for v in range(views)]
    if depths is not None:
        fields += [(depth_field(v), png) for v, (png, _) in enumerate(depths)]
    return fields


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
        crop = _png_pixels(self.images[v], what, bilevel=False, shape=(c * h, w))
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
        bits = _png_pixels(self.silhouettes[v], what, bilevel=True, shape=(size, size))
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
        _png_shape(self.depths[v], what, (h, w))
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


def _png_shape(data, what: str, shape: tuple[int, int]) -> None:
    """Refuse a payload that is not a greyscale PNG of ``shape`` (H, W) pixels by its header,
    before anything is decoded (a header may claim any size: decoding then holds at most
    2 H W bytes)."""
    view = memoryview(data)
    if len(view) < 33 or bytes(view[:8]) != PNG_SIGNATURE or bytes(view[12:16]) != b"IHDR":
        raise SampleError(f"{what}: not a PNG")
    got = int.from_bytes(view[20:24], "big"), int.from_bytes(view[16:20], "big")
    if got != tuple(shape):
        raise SampleError(f"{what}: PNG header says {got[0]} x {got[1]} px (H x W), "
                          f"meta.json needs {shape[0]} x {shape[1]}")
    if view[25] != 0 or view[24] not in (1, 8, 16):  # what png_bytes writes: one grey channel
        raise SampleError(f"{what}: PNG header says colour type {view[25]}, bit depth "
                          f"{view[24]}; the sample's PNGs are greyscale of 1, 8 or 16 bits")


def _png_pixels(data, what: str, bilevel: bool, shape: tuple[int, int]) -> np.ndarray:
    """A greyscale PNG's pixels: (H, W) uint8, or for ``bilevel`` its (H, ceil(W / 8)) packed
    rows; through :func:`png_rows` when the PNG allows, else cv2. ``shape``: the (H, W) the
    header must give."""
    _png_shape(data, what, shape)
    try:
        rows = png_rows(data)
    except (ValueError, zlib.error) as e:
        raise SampleError(f"{what}: corrupt PNG ({e})") from None
    depth = memoryview(data)[24] if rows is not None else None
    if rows is not None and depth == (1 if bilevel else 8):
        return rows
    img = decode_png(data, what)
    if img.ndim != 2:
        raise SampleError(f"{what}: a {img.shape[2]}-channel PNG where greyscale is expected")
    return np.packbits(img > 127, axis=-1) if bilevel else img


def _need(fields: dict, name: str, where: str):
    if name not in fields:
        raise SampleError(f"{where}: missing field {name!r}")
    return fields[name]


def decode_sample(fields: dict, source: str = "") -> ObjectSample:
    """Fields ({suffix: bytes}, e.g. one tar sample) -> :class:`ObjectSample`.

    Raises:
        SampleError: a field is missing or unreadable, or the counts disagree (names the
            source and key).
    """
    key = fields.get("__key__", "?")
    where = f"{source}: sample {key}" if source else f"sample {key}"
    try:
        meta = json.loads(bytes(_need(fields, "meta.json", where)))
        version = meta.get("schema_version") if isinstance(meta, dict) else None
        if version in RETIRED_SCHEMAS:
            raise SampleError(f"{where}: schema_version {version} ({RETIRED_SCHEMAS[version]})")
        if version not in SCHEMA_VERSIONS:
            raise SampleError(f"{where}: schema_version {version} is not one of "
                              f"{SCHEMA_VERSIONS}")
        expected = RAW_SCHEMA_VERSION if meta.get("image_format", "png") == "raw" else \
            STANDARD_SCHEMA_VERSION if meta.get("image_layout") == "standard" else SCHEMA_VERSION
        if version != expected:
            raise SampleError(f"{where}: schema_version {version} with the images of schema "
                              f"{expected} (meta.json's image_format / image_layout)")
        check_meta(meta, where)
        # Stored cameras are not to be replaced by derived ones, nor the depth maps' by K.
        needed = CAMERA_FIELDS if meta.get("cameras") == "cameras.json" else ()
        if "depth_boxes" in meta and meta.get("depth_size") != meta.get("image_size"):
            needed += (DEPTH_K,)
        for name in needed:
            _need(fields, name, where)
    except SampleError:
        raise
    except Exception as e:
        raise SampleError(f"{where}: unreadable meta.json ({type(e).__name__}: {e})") from None
    arrays = {name: _array(fields, name, where) for name in ARRAY_FIELDS}
    cams = {name: _array(fields, name, where) for name in CAMERA_FIELDS + (DEPTH_K,)
            if name in fields}
    views = int(meta["views"])
    if meta.get("image_format", "png") == "raw":
        images, sils = _raw_views(fields, meta, where)
    else:
        images = [_need(fields, image_field(v), where) for v in range(views)]
        sils = ([_need(fields, silhouette_field(v), where) for v in range(views)]
                if meta.get("silhouettes") else None)
    depths = [_need(fields, depth_field(v), where) for v in range(views)] \
        if "depth_boxes" in meta else None
    return make_sample(key, meta, arrays["partial.npy"], arrays["gt.npy"],
                       arrays["metadata.npy"], cams.get("K.npy"), cams.get("R.npy"),
                       cams.get("t.npy"), images, sils, source, depths, cams.get(DEPTH_K))


def _array(fields: dict, name: str, where: str) -> np.ndarray:
    """Member ``name`` of a sample as an array (:func:`npy_array`), its failure naming it."""
    try:
        return npy_array(_need(fields, name, where))
    except SampleError:
        raise
    except Exception as e:
        raise SampleError(f"{where}: unreadable {name} ({type(e).__name__}: {e})") from None


def _raw_views(fields: dict, meta: dict, where: str):
    """Per-view (read-only) arrays of a raw sample's ``images.npy`` / ``silhouettes.npy``."""
    views, size = int(meta["views"]), int(meta["image_size"])
    images = _array(fields, RAW_IMAGES, where)
    sils = _array(fields, RAW_SILHOUETTES, where) if meta.get("silhouettes") else None
    if images.dtype != np.uint8 or images.shape != (views, int(meta["image_channels"]), size,
                                                    size):
        raise SampleError(f"{where}: inconsistent {RAW_IMAGES} shape/dtype")
    if sils is not None and (sils.dtype != np.uint8 or sils.shape != (views, size,
                                                                        -(-size // 8))):
        raise SampleError(f"{where}: inconsistent {RAW_SILHOUETTES} shape/dtype")
    return list(images), (list(sils) if sils is not None else None)


def make_sample(key, meta, partial, gt, metadata, K, R, t, images, silhouettes,
                source="", depths=None, depth_K=None) -> ObjectSample:
    """Build an :class:`ObjectSample` and check that its arrays agree with ``meta``."""
    where = f"{source}: sample {key}" if source else f"sample {key}"
    views = int(meta["views"])
    for name, arr in (("partial", partial), ("gt", gt)):
        want = (sum(meta[f"{name}_counts"]), 3)
        if arr.shape != want or arr.dtype != np.float32:
            raise SampleError(f"{where}: inconsistent {name}.npy: {arr.dtype} {arr.shape}, "
                              f"meta.json {name}_counts need float32 {want}")
    checks = [
        (metadata.shape == (views, 5) and metadata.dtype.kind == "f", "metadata.npy shape/dtype"),
        (len(meta["partial_counts"]) == views and len(meta["gt_counts"]) == views,
         "per-view counts"),
        (K is None or (K.shape == (views, 3, 3) and R is not None and R.shape == (views, 3, 3)
                       and t is not None and t.shape == (views, 3)
                       and all(a.dtype.kind == "f" for a in (K, R, t))), "camera shapes/dtypes"),
        (len(images) == views, "image count"),
        (depths is None or (len(depths) == views and K is not None
                            and len(meta.get("depth_boxes", ())) == views), "depth maps"),
        (depth_K is None or (depth_K.shape == (views, 3, 3) and depth_K.dtype.kind == "f"),
         "depth_K shape/dtype"),
    ]
    for ok, what in checks:
        if not ok:
            raise SampleError(f"{where}: inconsistent {what}")
    arrays = {"partial.npy": partial, "gt.npy": gt, "metadata.npy": metadata, "K.npy": K,
              "R.npy": R, "t.npy": t, DEPTH_K: depth_K}
    for name, arr in arrays.items():  # a NaN would pass into every loss unseen
        if isinstance(arr, np.ndarray) and not np.isfinite(arr).all():  # (HDF5: not read)
            raise SampleError(f"{where}: {name} holds NaN or infinite values")
    return ObjectSample(key, meta, partial, gt, metadata, K, R, t, images, silhouettes, source,
                        depths, depth_K)
