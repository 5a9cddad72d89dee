"""HDF5 split files: the object samples of :mod:`vipcdata.storage.codec` with random access.

Layout of ``<split>.h5`` (docs/FORMAT.md, "HDF5"): root attributes ``schema``,
``schema_version``, ``split``, ``samples``, ``pairs``, ``categories`` (JSON), ``config`` (JSON);
``/keys`` the sample keys in order; ``/objects/<key>/`` one group per object with datasets
``partial``, ``gt``, ``metadata`` and, when known, ``K``, ``R``, ``t``, ``images`` and
``silhouettes`` and, from ``vipc shard --depth``, ``depths`` (every view's PNG, i.e.
compressed, bytes one after another, with ``image_offsets`` / ``silhouette_offsets`` /
``depth_offsets`` (V + 1,); ``depth_K`` when the depth maps' size is not the images'), and the
``meta`` JSON as an attribute
(also in the root ``meta`` dataset, in ``keys`` order). The object group is the unit of storage;
its datasets are contiguous, so one view's cloud or image is one small read.
Written under a temporary name and renamed when complete; byte-identical for the same input
(no timestamps).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .codec import make_sample
from .errors import SampleError
from .manifest import category_table
from .payloads import npy_array
from .sample import ObjectSample
from .schema import DEPTH_K, RESHARD, check_meta, depth_field, image_field, silhouette_field

SCHEMA = "vipc-hdf5"
SCHEMA_VERSION = 2  # 1 held schema-1 object samples (BGR(A) PNGs)
_ARRAYS = {"partial.npy": "partial", "gt.npy": "gt", "metadata.npy": "metadata",
           "K.npy": "K", "R.npy": "R", "t.npy": "t", DEPTH_K: "depth_K"}
_BLOBS = (("images", image_field), ("silhouettes", silhouette_field), ("depths", depth_field))


def _group(parent, name: str):
    """A group without modification times (byte-identical files)."""
    import h5py

    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    return h5py.Group(h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl))


class HDF5Writer:
    """Appends object samples (codec fields) to ``path`` via a temporary file."""

    def __init__(self, path, split: str):
        import h5py

        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        self.split = split
        self._f = h5py.File(self.tmp, "w", libver="earliest")
        self._objects = _group(self._f, "objects")
        self._keys: list[str] = []
        self._metas: list[str] = []
        self._cats: dict[str, list[int]] = {}

    def add(self, key: str, fields) -> None:
        """Store one sample given as [(field, payload)] (the tar member suffixes)."""
        fields = dict(fields)
        meta = json.loads(fields["meta.json"])
        g = _group(self._objects, key)
        g.attrs["meta"] = fields["meta.json"].decode()
        for name, ds in _ARRAYS.items():
            if name in fields:
                g.create_dataset(ds, data=npy_array(fields[name]), track_times=False)
        for ds, fname in _BLOBS:
            names = [fname(v) for v in range(meta["views"])]
            if all(n in fields for n in names):
                blobs = [fields[n] for n in names]
                g.create_dataset(ds, data=np.frombuffer(b"".join(blobs), np.uint8),
                                 track_times=False)
                g.create_dataset(f"{ds[:-1]}_offsets", track_times=False, data=np.cumsum(
                    [0] + [len(b) for b in blobs], dtype=np.int64))
        self._keys.append(key)
        self._metas.append(fields["meta.json"].decode())
        c = self._cats.setdefault(meta["synset"], [0, 0])
        c[0] += 1
        c[1] += len(meta["listed_views"])

    def close(self, config: dict, source: str) -> dict:
        """Write the index and attributes, rename into place; returns the totals record."""
        import h5py

        totals = {"nsamples": len(self._keys), "pairs": sum(c[1] for c in self._cats.values()),
                  "categories": {k: self._cats[k] for k in sorted(self._cats)}}
        for name, values in (("keys", self._keys), ("meta", self._metas)):
            self._f.create_dataset(name, data=np.array(values, dtype=object),
                                   dtype=h5py.string_dtype(), track_times=False)
        attrs = self._f.attrs
        attrs["schema"], attrs["schema_version"] = SCHEMA, SCHEMA_VERSION
        attrs["split"], attrs["source"] = self.split, source
        attrs["samples"], attrs["pairs"] = totals["nsamples"], totals["pairs"]
        attrs["categories"] = json.dumps(category_table([totals]), sort_keys=True)
        attrs["config"] = json.dumps(config, sort_keys=True)
        self._f.close()
        os.replace(self.tmp, self.path)
        return totals

    def abort(self) -> None:
        self._f.close()
        self.tmp.unlink(missing_ok=True)


class HDF5Objects:
    """Random access to the object samples of one ``<split>.h5``.

    The file is opened lazily in each process (h5py handles must not cross a fork), so an
    instance can be handed to DataLoader workers.
    """

    def __init__(self, path):
        import h5py

        self.path = Path(path)
        try:
            with h5py.File(self.path, "r") as f:
                if f.attrs.get("schema") != SCHEMA:
                    raise SampleError(f"{self.path}: not a vipc HDF5 file")
                if int(f.attrs["schema_version"]) != SCHEMA_VERSION:
                    raise SampleError(
                        f"{self.path}: schema_version {f.attrs['schema_version']} is not "
                        f"{SCHEMA_VERSION} ({RESHARD} --format hdf5)")
                self.keys = [k.decode() for k in f["keys"][()]]
                self.attrs = {k: f.attrs[k] for k in f.attrs}
                metas = [json.loads(m) for m in f["meta"][()]]
        except SampleError:
            raise
        except (OSError, KeyError, TypeError, ValueError) as e:  # a file from anyone
            raise SampleError(f"{self.path}: unreadable HDF5 ({type(e).__name__}: "
                                    f"{e})") from None
        for key, meta in zip(self.keys, metas):
            check_meta(meta, f"{self.path}: object {key}")
        self.metas = metas  # parsed once: an item then costs only its array reads
        self.listed_views = [m["listed_views"] for m in metas]
        self.synsets = [m["synset"] for m in metas]
        self._objects = None
        self._pid = None

    def __len__(self) -> int:
        return len(self.keys)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_objects"] = state["_pid"] = None
        return state

    def _group(self):
        import h5py

        if self._objects is None or self._pid != os.getpid():
            self._objects, self._pid = h5py.File(self.path, "r")["objects"], os.getpid()
        return self._objects

    def __getitem__(self, index: int) -> ObjectSample:
        """The object sample; clouds and images stay in the file until a view is asked for."""
        key = self.keys[index]
        try:
            g = self._group()[key]
            meta = self.metas[index]
            cams = ("K", "R", "t") if meta["cameras"] == "cameras.json" else ()
            small = {name: g[name][()] if name in cams or name == "metadata" else None
                     for name in ("metadata", "K", "R", "t")}
            images = _Blobs(g["images"], g["image_offsets"][()])
            sils = (_Blobs(g["silhouettes"], g["silhouette_offsets"][()])
                    if meta["silhouettes"] else None)
            depths = _Blobs(g["depths"], g["depth_offsets"][()]) if "depth_boxes" in meta \
                else None
            return make_sample(key, meta, g["partial"], g["gt"], small["metadata"],
                                     small["K"], small["R"], small["t"], images, sils,
                                     str(self.path), depths,
                                     g["depth_K"][()] if "depth_K" in g else None)
        except (KeyError, OSError) as e:
            raise SampleError(f"{self.path}: object {key}: unreadable ({e})") from None


class _Blobs:
    """The PNG payloads of one object, read one view at a time."""

    def __init__(self, dataset, offsets: np.ndarray):
        self.dataset, self.offsets = dataset, offsets

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, v: int) -> np.ndarray:
        return self.dataset[self.offsets[v]:self.offsets[v + 1]]
