"""Our shards in other pipelines: a whole-sample decoder and a pairs stage for webdataset, wids
and Hugging Face ``datasets`` (docs/FORMAT.md "Reading our shards elsewhere").

A sample's planar image PNGs are the views' RGB(A) planes cropped to a box that only
``meta.json`` knows, and its clouds are every view's one after another, split by counts that
only ``meta.json`` holds. So no per-field decoder (webdataset's ``.decode(...)`` handlers see
one field at a time) can make an image or a view's cloud of them: decoding is a whole-sample
stage, ``.map(decode_sample)``. It goes through :func:`vipcdata.storage.codec.decode_sample`,
the decoding :class:`vipcdata.streaming.stream.ShardStream` uses, so its arrays are the
stream's, bit for bit (tests/vipcdata/test_wds.py).

:func:`sample_fields` takes a sample as each library hands it over: webdataset (``{field:
bytes}``), wids (``{".field": BytesIO}``) and Hugging Face ``datasets`` (json decoded to dicts,
``.npy`` to nested lists or arrays, images as ``{"bytes", "path"}`` once their decoding is
turned off).
"""

from __future__ import annotations

import io
import json

import numpy as np

from ..storage import codec  # codec.decode_sample: this module's takes a webdataset sample
from ..storage.errors import SampleError
from ..storage.payloads import npy_bytes
from ..storage.sample import ObjectSample
from ..storage.schema import CAMERA_FIELDS, DEPTH_K, RAW_IMAGES, RAW_SILHOUETTES
from ..storage.tree import ReleaseCameras
from .collate import collate_pairs
from .pairs import PairConfig, derive_seed, expand

# The dtype of each .npy field, to rebuild one that a reader handed over decoded (Hugging Face
# turns arrays into nested lists: the values are exact, the dtype is not kept).
NPY_DTYPES = {"partial.npy": np.float32, "gt.npy": np.float32, "metadata.npy": np.float64,
              "K.npy": np.float64, "R.npy": np.float64, "t.npy": np.float64,
              DEPTH_K: np.float64, RAW_IMAGES: np.uint8, RAW_SILHOUETTES: np.uint8}
_BYTES = (bytes, bytearray, memoryview)
# webdataset lower-cases field names by default: K.npy arrives as k.npy, depth_K.npy as
# depth_k.npy.
_CANONICAL = {name.lower(): name for name in CAMERA_FIELDS + (DEPTH_K,)}


def sample_fields(sample: dict) -> dict:
    """A sample as webdataset, wids or Hugging Face ``datasets`` gives it -> ``{field: bytes}``
    as our tar reader gives it (``__key__`` and the other ``__...__`` entries kept).

    Raises:
        SampleError: a field was decoded by the reader in a way that loses its bytes (an image
            decoded to pixels): names the sample, the field and how to keep the bytes.
    """
    key = sample.get("__key__", "?")
    out = {}
    for name, value in sample.items():
        if name.startswith("__"):
            out[name] = value
            continue
        field = name[1:] if name.startswith(".") else name  # wids keeps the dot
        field = _CANONICAL.get(field, field)
        if value is None:  # Hugging Face: a column that this sample does not have
            continue
        if isinstance(value, io.IOBase):  # wids
            value = value.read() if not hasattr(value, "getvalue") else value.getvalue()
        elif isinstance(value, dict) and field.endswith(".json"):
            # Hugging Face fills the keys other samples have with None.
            value = json.dumps({k: v for k, v in value.items() if v is not None}).encode()
        elif isinstance(value, dict) and isinstance(value.get("bytes"), _BYTES):
            value = value["bytes"]  # a Hugging Face image with decoding off
        elif field.endswith(".npy") and not isinstance(value, _BYTES):
            arr = np.asarray(value, dtype=NPY_DTYPES.get(field))
            value = npy_bytes(arr)
        elif not isinstance(value, _BYTES):
            raise SampleError(
                f"sample {key}: field {field!r} was decoded to {type(value).__name__} before "
                f"vipcdata.wds.decode_sample; it needs the stored bytes: no .decode(...) before "
                f"it in webdataset, transformations=[] in wids, .decode(False) (or "
                f"datasets.Image(decode=False)) in Hugging Face datasets")
        out[field] = value
    return out


def _source(fields: dict) -> str:
    return str(fields.get("__url__") or fields.get("__shard__") or "")


def object_arrays(obj: ObjectSample, release_cameras: ReleaseCameras = ReleaseCameras()) -> dict:
    """An :class:`ObjectSample` as plain arrays (V views, S the stored image side, C its
    channels; docs/FORMAT.md "Reading our shards elsewhere").

    Returns:
        dict: ``meta`` (the ``meta.json`` dict); ``image`` (V, S, S, C) uint8 RGB(A), straight
        alpha; ``silhouette`` (V, S, S) uint8 0/255 (only when the tree has silhouettes);
        ``partial`` and ``gt``: lists of V (N_v, 3) / (P_v, 3) float32, each in its own
        view's frame; ``metadata`` (V, 5) float64; ``K``, ``R``, ``t`` (V, 3, 3), (V, 3, 3),
        (V, 3) float64 world -> camera (derived by ``release_cameras`` for shards of the
        public release, as the loaders do); with depth maps (``vipc shard --depth``) ``depth``
        (V, D, D) float32 camera z, 0 where there is no surface, and ``depth_K`` (V, 3, 3)
        float64 their intrinsics.
    """
    views, size = obj.views, int(obj.meta["image_size"])
    out = {"meta": dict(obj.meta),
           "image": np.ascontiguousarray(
               np.stack([obj.planes(v) for v in range(views)]).transpose(0, 2, 3, 1))}
    if obj.silhouettes is not None:
        out["silhouette"] = np.stack([obj.silhouette(v) for v in range(views)])
    out["partial"] = [np.array(obj.partial_view(v)) for v in range(views)]
    out["gt"] = [np.array(obj.gt_view(v)) for v in range(views)]
    out["metadata"] = np.array(obj.metadata)
    K, R, t = (obj.K, obj.R, obj.t) if obj.K is not None else \
        release_cameras.cameras(obj.metadata, size)
    out.update(K=np.array(K), R=np.array(R), t=np.array(t))
    if obj.has_depth:
        out["depth"] = np.stack([obj.depth(v) for v in range(views)])
        out["depth_K"] = np.stack([obj.depth_camera(v) for v in range(views)])
    return out


def decode_sample(sample: dict, release_cameras: ReleaseCameras = ReleaseCameras()) -> dict:
    """One object sample of our shards, as webdataset, wids or Hugging Face ``datasets`` reads
    it (:func:`sample_fields`), -> plain arrays (:func:`object_arrays`), with the sample's
    ``__key__``, ``__url__`` and other ``__...__`` entries. For ``.map(decode_sample)``.

    Raises:
        SampleError: a field is missing, undecodable or already decoded (names the sample).
    """
    fields = sample_fields(sample)
    out = {k: v for k, v in fields.items() if k.startswith("__")}
    out.update(object_arrays(codec.decode_sample(fields, _source(fields)), release_cameras))
    return out


def pairs(config: PairConfig = PairConfig(), seed: int = 0, epoch: int = 0):
    """A webdataset pipeline stage: object samples (raw, as :func:`decode_sample` takes them)
    -> training pairs, each a batch of THE CONTRACT (docs/FORMAT.md "Loader batches") without
    its batch dimension: ``partial`` (N, 3), ``gt`` (P, 3), ``image`` (3, S, S), ``silhouette``
    (1, S, S) float32, ``K`` (3, 3), ``R`` (3, 3), ``t`` (3,) float32, ``view_partial``,
    ``view_image`` () int64 tensors, ``category`` and ``model`` str. ``.batched(B)`` (or
    torch's ``default_collate``) stacks them into the contract's batch.

    An object gives one pair per listed view, as ``config`` pairs, frames, normalises and
    resamples them, with the random choices :class:`vipcdata.loaders.ShardStream` makes in
    epoch ``epoch`` for ``StreamConfig(seed=seed)``: without shuffling, the pairs of its
    batches in order. For ``.compose(pairs(...))`` or as a stage of ``wds.DataPipeline``.
    """
    def stage(samples):
        for sample in samples:
            fields = sample_fields(sample)
            obj = codec.decode_sample(fields, _source(fields))
            for spec in expand(obj, config, derive_seed(seed, epoch, 0, obj.key)):
                batch = collate_pairs([spec.make()], config)
                yield {k: v[0] for k, v in batch.items()}
    return stage
