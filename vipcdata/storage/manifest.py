"""Shard manifests: the ``<split>.json`` document `vipc shard` writes (docs/FORMAT.md), read back
from any URL and checked.

A manifest is a wids shard index (``__kind__``, ``wids_version``, ``name``, ``shardlist``) with
vipc extras: schema and version, the object-sample schema, sample and pair counts per split,
shard and category, each shard's size and sha256 (checked as it streams), the HDF5 file if any,
the source tree and the options of the run (a rerun with others is refused).
"""

from __future__ import annotations

import json

from .. import layout
from .errors import ShardError
from .fetch import ReadConfig, local_path, read_bytes

MANIFEST_SCHEMA = "vipc-shards"
MANIFEST_VERSION = 1


def read_manifest(path, read=None) -> dict:
    """Load and check a ``<split>.json`` manifest: a local path, or any URL that
    :mod:`vipcdata.storage.fetch` reads (``file://``, ``http(s)://``, fsspec schemes), with the
    retries of ``read`` (a :class:`vipcdata.storage.fetch.ReadConfig`, default its defaults).

    Raises:
        ShardError: unreadable, not a vipc shard manifest, or of another schema version.
    """
    where = local_path(path) or str(path)
    try:
        m = json.loads(read_bytes(str(path), read or ReadConfig()))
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
    return m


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
