"""What an object sample holds: schema versions, field names, the key, and meta.json's bounds.

Field names are the tar member suffixes (``<key>.<field>``); docs/FORMAT.md ("Object samples")
is the contract. :func:`check_meta` holds a sample's ``meta.json`` to what
:func:`vipcdata.storage.codec.encode_object` writes before any of its numbers is used.
"""

from __future__ import annotations

import math
import urllib.parse

from .errors import SampleError, shown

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
ARRAY_FIELDS = ("partial.npy", "gt.npy", "metadata.npy")
CAMERA_FIELDS = ("K.npy", "R.npy", "t.npy")
DEPTH_K = "depth_K.npy"  # with depth maps of another size than the images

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
