"""Shard manifests: the ``<split>.json`` document `vipc shard` writes (docs/FORMAT.md), read back
from any URL and checked.

A manifest is a wids shard index (``__kind__``, ``wids_version``, ``name``, ``shardlist``) with
vipc extras: schema and version, the object-sample schema, sample and pair counts per split,
shard and category, each shard's size and sha256 (checked as it streams), the HDF5 file if any,
the source tree and the options of the run (a rerun with others is refused).

A manifest may come from anyone (a lab's server, a dataset hub), so :func:`read_manifest`
checks every field a reader uses before any shard is opened: types, counts within
``MAX_COUNT``, sizes within ``MAX_SHARD_BYTES``, 64-hex-digit digests, categories that are
folder names and either known or recorded as custom ones, and each shard name against the trust
rule of :func:`vipcdata.storage.locations.shard_location`.
"""

from __future__ import annotations

import json

from .. import layout
from .errors import ShardError, shown
from .fetch import read_bytes
from .hashing import is_sha256
from .locations import foreign_reason, local_path, shard_location
from .read_config import ReadConfig

MANIFEST_SCHEMA = "vipc-shards"
MANIFEST_VERSION = 1
# Bounds of a manifest's numbers: far above any real dataset (ShapeNet-ViPC: 38k objects, 0.9M
# pairs, shards of ~1 GB), low enough that no count or size can make a reader allocate for it.
MAX_COUNT = 10 ** 9
MAX_SHARD_BYTES = 1 << 40
MAX_MANIFEST_BYTES = 1 << 28  # ~1M shards' records


def read_manifest(path, read=None) -> dict:
    """Load and check a ``<split>.json`` manifest: a local path, or any URL that
    :mod:`vipcdata.storage.fetch` reads (``file://``, ``http(s)://``, fsspec schemes), with the
    retries of ``read`` (a :class:`vipcdata.storage.read_config.ReadConfig`, default its defaults).

    Raises:
        ShardError: unreadable, not a vipc shard manifest, of another schema version, or a
            field that is not what a manifest holds (one line naming the field, module
            docstring); a shard name the trust rule refuses unless
            ``read.allow_foreign_shards``.
    """
    where = local_path(path) or str(path)
    read = read or ReadConfig()
    try:
        m = json.loads(read_bytes(str(path), read, MAX_MANIFEST_BYTES))
    except RecursionError:
        raise ShardError(f"{where}: unreadable manifest (nested too deeply)") from None
    except ValueError as e:
        if isinstance(e, ShardError):
            raise ShardError(f"{where}: unreadable manifest ({str(e).partition(': ')[2]})") \
                from None
        raise ShardError(f"{where}: unreadable manifest ({e})") from None
    if not isinstance(m, dict) or m.get("schema") != MANIFEST_SCHEMA:
        raise ShardError(f"{where}: not a vipc shard manifest")
    if m.get("schema_version") != MANIFEST_VERSION:
        raise ShardError(f"{where}: manifest schema_version {m.get('schema_version')} is not "
                         f"{MANIFEST_VERSION}")
    check_fields(m, str(path), read.allow_foreign_shards)
    return m


def _count(value, what: str, where: str) -> int:
    if type(value) is not int or not 0 <= value <= MAX_COUNT:  # bool is not a count
        raise ShardError(f"{where}: {what} is {shown(value)}, not an integer in [0, {MAX_COUNT}]")
    return value


def _synset(syn, where: str) -> None:
    try:
        ok = isinstance(syn, str) and bool(layout.category_id(syn))
    except ValueError:
        ok = False
    if not ok:
        raise ShardError(f"{where}: category {shown(syn)} cannot name a category folder")


def check_fields(m: dict, path: str, allow_foreign: bool) -> None:
    """Check every field of manifest ``m`` (read from ``path``) that a reader uses (module
    docstring).

    Raises:
        ShardError: one line naming the manifest and the field.
    """
    where = local_path(path) or path
    for key, kind in (("name", str), ("config", dict), ("categories", dict),
                      ("shardlist", list)):
        if not isinstance(m.get(key), kind):
            raise ShardError(f"{where}: field {key!r} is missing or not a {kind.__name__}")
    hdf5 = m.get("hdf5")
    if hdf5 is not None and not (isinstance(hdf5, str) and hdf5 and "/" not in hdf5
                                 and foreign_reason(hdf5) is None):
        raise ShardError(f"{where}: field 'hdf5' {shown(hdf5)} is not a file name beside it")
    _count(m.get("samples"), "samples", where)
    _count(m.get("pairs"), "pairs", where)
    _count(m.get("sample_schema_version"), "sample_schema_version", where)
    for syn, c in m["categories"].items():
        _synset(syn, f"{where}: categories")
        here = f"{where}: categories[{shown(syn)}]"
        if not isinstance(c, dict):
            raise ShardError(f"{here} is not a record")
        known = layout.CATEGORY_NAMES.get(syn, syn)  # a custom category records its folder
        if c.get("name") != known:
            raise ShardError(f"{here}: name {shown(c.get('name'))} is not {shown(known)}")
        _count(c.get("samples"), "samples", here)
        _count(c.get("pairs"), "pairs", here)
    names = set()
    for k, rec in enumerate(m["shardlist"]):
        here = f"{where}: shardlist[{k}]"
        if not isinstance(rec, dict):
            raise ShardError(f"{here} is not a record")
        if not isinstance(rec.get("url"), str):
            raise ShardError(f"{here}: url {shown(rec.get('url'))} is not a string")
        here = f"{here} ({shown(rec['url'])})"
        if rec["url"] in names:
            raise ShardError(f"{here}: listed twice")
        names.add(rec["url"])
        _count(rec.get("nsamples"), "nsamples", here)
        _count(rec.get("pairs"), "pairs", here)
        size = rec.get("bytes")
        if type(size) is not int or not 0 <= size <= MAX_SHARD_BYTES:
            raise ShardError(f"{here}: bytes is {shown(size)}, not an integer in "
                             f"[0, {MAX_SHARD_BYTES}]")
        if not is_sha256(rec.get("sha256")):
            raise ShardError(f"{here}: sha256 {shown(rec.get('sha256'))} is not 64 hex digits")
        cats = rec.get("categories")
        if not isinstance(cats, dict):
            raise ShardError(f"{here}: categories is not a record")
        for syn, c in cats.items():
            if syn not in m["categories"]:
                raise ShardError(f"{here}: category {shown(syn)} is not in the manifest's "
                                 f"categories")
            if not (isinstance(c, list) and len(c) == 2):
                raise ShardError(f"{here}: categories[{shown(syn)}] is not [samples, pairs]")
            _count(c[0], f"categories[{shown(syn)}] samples", here)
            _count(c[1], f"categories[{shown(syn)}] pairs", here)
        shard_location(path, rec["url"], allow_foreign)


def category_table(records) -> dict:
    """The manifest's ``categories``: {synset: {name, samples, pairs}}, sorted, summed over
    ``records`` (each with ``categories`` {synset: [samples, pairs]})."""
    cats: dict[str, list[int]] = {}
    for rec in records:
        for syn, (n, p) in rec["categories"].items():
            c = cats.setdefault(syn, [0, 0])
            c[0] += n
            c[1] += p
    return {s: {"name": layout.CATEGORY_NAMES.get(s, s), "samples": n, "pairs": p}
            for s, (n, p) in sorted(cats.items())}


def build_manifest(split: str, records: list, config: dict, src: str, hdf5: str | None,
                   totals: list | None = None) -> dict:
    """The ``<split>.json`` document (module docstring).

    ``records`` are the tar shards (:meth:`vipcdata.storage.tar_writer.TarShard.close`'s);
    counts come from ``totals`` (records with ``nsamples``, ``pairs``, ``categories``), by
    default the shards themselves. ``config``: the run's options as
    :meth:`vipcdata.storage.shards.ShardConfig.to_json` gives them.
    """
    totals = records if totals is None else totals
    return {
        "__kind__": "wids-shard-index-v1", "wids_version": 1, "name": split,
        "schema": MANIFEST_SCHEMA, "schema_version": MANIFEST_VERSION,
        "sample_schema_version": config["sample_schema_version"],
        "samples": sum(r["nsamples"] for r in totals),
        "pairs": sum(r["pairs"] for r in totals),
        "categories": category_table(totals),
        "shardlist": [{k: r[k] for k in ("url", "nsamples", "pairs", "bytes", "sha256",
                                         "categories")} for r in records],
        "hdf5": hdf5, "source": src, "config": config,
    }
