"""The object sample: one ShapeNet-ViPC object with all its views, as bytes and back.

A sample is what one WebDataset tar sample (or one HDF5 object group) holds: every view's partial
and complete cloud, image, silhouette (when the tree has them), the 5-column metadata, the camera
(when the tree has ``cameras.json``), ids and category. Field names are the tar member suffixes
(``<key>.<field>``), payloads are ``.npy`` (no pickles), ``.png`` and ``.json``; docs/FORMAT.md
("Object samples") is the contract. :func:`encode_object` makes the fields of a
:class:`vipcdata.storage.tree.TreeObject`; :func:`decode_sample` turns fields back into an
:class:`ObjectSample` whose images stay PNG bytes until a view is asked for.

The format's parts have homes of their own: :mod:`.schema` (versions, field names, the key,
``meta.json``'s bounds), :mod:`.payloads` (``.npy`` and PNG bytes), :mod:`.sample`
(:class:`ObjectSample`) and :mod:`.errors` (``SampleError``).
"""

from __future__ import annotations

import json

import numpy as np

from .errors import SampleError
from .payloads import (PNG_IMAGE, PNG_MASK, PNG_SIGNATURE, decode_png, depth_png, from_planes,
                       nonzero_box, npy_array, npy_bytes, plane_png, png_bytes, png_rows,
                       to_planes)
from .sample import ObjectSample
from .schema import (ARRAY_FIELDS, CAMERA_FIELDS, DEPTH_K, IMAGE_FORMATS, IMAGE_LAYOUTS,
                     MAX_IMAGE_SIZE, MAX_POINTS, MAX_VIEWS, RAW_IMAGES, RAW_SCHEMA_VERSION,
                     RAW_SILHOUETTES, RESHARD, RETIRED_SCHEMAS, SCHEMA_VERSION, SCHEMA_VERSIONS,
                     STANDARD_SCHEMA_VERSION, check_meta, depth_field, image_field, key_synset,
                     sample_key, silhouette_field)

# The sample format's public path, as docs (docs/FORMAT.md) and users import it
# (``vipcdata.storage.codec.X``); each name's one home is the module it comes from.
__all__ = ["ARRAY_FIELDS", "CAMERA_FIELDS", "DEPTH_K", "IMAGE_FORMATS", "IMAGE_LAYOUTS",
           "MAX_IMAGE_SIZE", "MAX_POINTS", "MAX_VIEWS", "PNG_IMAGE", "PNG_MASK", "PNG_SIGNATURE",
           "RAW_IMAGES", "RAW_SCHEMA_VERSION", "RAW_SILHOUETTES", "RESHARD", "RETIRED_SCHEMAS",
           "SCHEMA_VERSION", "SCHEMA_VERSIONS", "STANDARD_SCHEMA_VERSION", "ObjectSample",
           "SampleError", "check_meta", "decode_png", "decode_sample", "depth_field", "depth_png",
           "encode_object", "from_planes", "image_field", "key_synset", "make_sample",
           "nonzero_box", "npy_array", "npy_bytes", "plane_png", "png_bytes", "png_rows",
           "sample_key", "silhouette_field", "to_planes"]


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
