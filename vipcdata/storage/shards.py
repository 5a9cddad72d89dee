"""`vipc shard`: a ShapeNet-ViPC-layout tree -> WebDataset tar shards (and/or HDF5) per split.

The orchestration: objects are read and encoded by an executor (:mod:`vipcdata.executors`), in
order, and written here. One sample per object holds all its views
(:mod:`vipcdata.storage.codec`). Shards are named ``<split>-%06d.tar``, written under a
temporary name and renamed when complete (:mod:`vipcdata.storage.tar_writer`); a manifest per
split (``<split>.json``, :mod:`vipcdata.storage.manifest`) lists shard names, sample and pair
counts, sha256 and categories. Output is byte-identical for the same input and options (fixed
member order, mtime, owner; deterministic PNG/npy/JSON encoding), whatever the worker count.

Resuming: after each finished shard a line goes to ``<split>.progress.jsonl``
(:mod:`vipcdata.storage.journal`); a rerun with the same options keeps the shards listed there
(checked by size) and continues with the next object.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .. import layout
from ..executors import Executor, map_objects
from . import verified
from .codec import encode_object
from .journal import Journal, check_options, finished_shards
from .manifest import build_manifest, read_manifest
from .remote import RemoteOutput, is_url
from .schema import (IMAGE_FORMATS, IMAGE_LAYOUTS, RAW_SCHEMA_VERSION, SCHEMA_VERSION,
                     STANDARD_SCHEMA_VERSION, sample_key)
from .tar_reader import iter_tar
from .tar_writer import TarShard, closed_size, sample_tar_size
from .tree import SplitSpec, TreeError, read_object, split_items

_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9,
          "t": 1e12, "tb": 1e12, "kib": 2 ** 10, "mib": 2 ** 20, "gib": 2 ** 30, "tib": 2 ** 40}


def parse_size(text: str) -> int:
    """``1GB`` -> 10**9, ``64MiB`` -> 2**26, ``5e8`` -> 500000000 bytes."""
    m = re.fullmatch(r"\s*([0-9.eE+]+)\s*([a-zA-Z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS:
        raise ValueError(f"not a size: {text!r} (e.g. 1GB, 500MB, 64MiB)")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


@dataclass(frozen=True)
class ShardConfig:
    """Options of a shard run; stored in every manifest, a rerun with others is refused.

    Attributes:
        formats: any of ``webdataset``, ``hdf5``.
        maxsize: bytes per tar shard, a sample never straddles two (0: no limit).
        maxcount: samples per tar shard (0: no limit).
        image_size: side of the stored images; 137x137 release images are resized (0: keep).
        image_format: ``png`` (default) or ``raw`` (uint8 arrays: no decoding when loading,
            several times the bytes; WebDataset only), see docs/FORMAT.md.
        image_layout: with ``png``: ``planar`` (default: cropped planes, the fast path) or
            ``standard`` (plain per-view RGB(A) PNGs that viewers and other pipelines read as
            the image; slower to load, docs/BENCHMARKS.md).
        split: which objects/views go into which split.
        depth: also store every view's depth map (trees of `vipc generate` only; for sensor
            partials at load time, ``PairConfig.sensor``).
        order: ``shuffled`` (default): a split's objects go into the shards in a fixed
            pseudo-random order (:func:`shuffled_order`), so every stretch of a shard holds every
            category; ``listed``: in the split's sorted order, which keeps each category in a
            few shards (``--categories`` then fetches only those) but streams a category at a
            time through a shuffle buffer smaller than a category (docs/FORMAT.md).
    """

    formats: tuple = ("webdataset",)
    maxsize: int = 10 ** 9
    maxcount: int = 0
    image_size: int = 224
    image_format: str = "png"
    split: SplitSpec = field(default_factory=SplitSpec)
    depth: bool = False
    order: str = "shuffled"
    image_layout: str = "planar"

    def __post_init__(self):
        bad = set(self.formats) - {"webdataset", "hdf5"}
        if bad or not self.formats:
            raise ValueError(f"formats must be webdataset and/or hdf5, got {self.formats}")
        if self.maxsize < 0 or self.maxcount < 0 or self.image_size < 0:
            raise ValueError("maxsize, maxcount and image_size must be >= 0")
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {IMAGE_FORMATS}, got "
                             f"{self.image_format!r}")
        if self.order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {self.order!r}")
        if self.image_layout not in IMAGE_LAYOUTS:
            raise ValueError(f"image_layout must be one of {IMAGE_LAYOUTS}, got "
                             f"{self.image_layout!r}")
        if self.image_layout == "standard" and self.image_format == "raw":
            raise ValueError("image_layout 'standard' is for PNG images (image_format 'png')")
        if self.image_format == "raw" and "hdf5" in self.formats:
            raise ValueError("image_format 'raw' is for WebDataset shards only (HDF5 keeps PNG)")

    def to_json(self) -> dict:
        d = asdict(self)
        d["formats"] = list(self.formats)
        d["split"] = self.split.to_json()
        if not self.depth:  # absent, as in shards made before depth maps could be stored
            del d["depth"]
        if self.order == "listed":  # absent, as in shards made before the order was chosen
            del d["order"]
        if self.image_layout == "planar":  # absent, as in shards made before the choice
            del d["image_layout"]
        # Sample layouts have changed: shards of another one are not resumed.
        d["sample_schema_version"] = sample_schema(self.image_format, self.image_layout)
        return d


ORDERS = ("shuffled", "listed")


def shuffled_order(split: str, items: list) -> list:
    """``items`` ((object key, views) pairs) sorted by sha256 of ``<split>/<synset>/<model>``:
    an order that mixes categories, the same on every machine and for every worker count, and in
    which an object keeps its place relative to the others when objects are added or left out."""
    def rank(item) -> bytes:
        key = item[0]
        return hashlib.sha256(f"{split}/{key.synset}/{key.model}".encode()).digest()

    return sorted(items, key=rank)


def sample_schema(image_format: str, image_layout: str = "planar") -> int:
    """The object-sample schema version that ``image_format`` and ``image_layout`` write."""
    if image_format == "raw":
        return RAW_SCHEMA_VERSION
    return STANDARD_SCHEMA_VERSION if image_layout == "standard" else SCHEMA_VERSION


def shard_name(split: str, index: int) -> str:
    """``<split>-%06d.tar``: the name of a split's shard number ``index``."""
    return f"{split}-{index:06d}.tar"


def _encode_task(args):
    """Worker: read + encode one object; returns (index, key, fields | None, reason)."""
    index, root, key, listed, image_size, image_format, seed, image_layout = args
    try:
        obj = read_object(root, key, listed, image_size, depth=seed is not None)
        return index, key, encode_object(obj, image_format, seed, image_layout), \
            len(obj.listed_views), ""
    except TreeError as e:
        return index, key, None, 0, str(e)
    except Exception as e:  # a bug or an environment problem: one line, the run goes on
        return index, key, None, 0, f"{key.synset}/{key.model}: {type(e).__name__}: {e}"


@dataclass
class SplitSummary:
    split: str
    objects: int = 0
    written: int = 0
    resumed: int = 0
    failed: int = 0
    shards: int = 0
    bytes: int = 0
    pairs: int = 0
    skipped: bool = False

    def line(self) -> str:
        if self.skipped:
            return f"{self.split}: already complete ({self.shards} shards), skipped"
        return (f"{self.split}: {self.objects} objects -> {self.written} written, {self.resumed} "
                f"kept from finished shards, {self.failed} failed; {self.shards} shards, "
                f"{self.pairs} pairs, {self.bytes / 1e6:.1f} MB")


@dataclass
class Summary:
    splits: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    seconds: float = 0.0

    @property
    def failed(self) -> int:
        return sum(s.failed for s in self.splits)

    def lines(self) -> list[str]:
        return [s.line() for s in self.splits] + [
            f"done in {self.seconds:.1f} s; {self.failed} failed objects"
            + (" (see failures.jsonl)" if self.failed else "")]


def _shard_split(src: Path, out: Path, split: str, items: list, cfg: ShardConfig,
                 executor: Executor, progress: bool, log, upload=None,
                 seed: int | None = None) -> tuple[SplitSummary, list]:
    from tqdm import tqdm

    from .hdf5 import HDF5Writer

    summary = SplitSummary(split, objects=len(items))
    failures: list[dict] = []
    man_path = out / f"{split}.json"
    want_tar = "webdataset" in cfg.formats
    h5_name = f"{split}.h5" if "hdf5" in cfg.formats else None
    if man_path.is_file():
        done = read_manifest(man_path)
        check_options(man_path, done, cfg.to_json())
        complete = all((out / r["url"]).is_file() and (out / r["url"]).stat().st_size ==
                       r["bytes"] for r in (done["shardlist"] if want_tar else []))
        if complete and (not h5_name or (out / h5_name).is_file()):
            summary.skipped, summary.shards = True, len(done["shardlist"])
            return summary, failures
    prog_path = out / f"{split}.progress.jsonl"
    kept = finished_shards(prog_path, cfg.to_json(), out, log) if want_tar else []
    prog = Journal(prog_path, cfg.to_json(), kept) if want_tar else None
    records = list(kept)
    written: list[dict] = []  # shards this run wrote (and hashed as it wrote them)
    for rec in kept:
        failures += rec.get("failures", [])
    h5 = HDF5Writer(out / h5_name, split) if h5_name else None
    h5_totals = None
    start = kept[-1]["objects"][1] if kept else 0
    summary.resumed = sum(r["nsamples"] for r in kept)
    summary.failed = len(failures)
    bar = tqdm(total=len(items), initial=start, unit="obj", disable=not progress,
               dynamic_ncols=True, desc=f"shard {split}")
    shard, shard_fail, shard_start = None, [], start
    results = None

    def finish(stop: int) -> None:
        """Close the current shard, covering objects [shard_start, stop)."""
        nonlocal shard, shard_fail, shard_start
        rec = shard.close()
        rec.update(objects=[shard_start, stop], failures=shard_fail)
        if upload:  # before it counts as done: a resumed run never skips an unsent shard
            upload(out / rec["url"])
        prog.add(rec)
        records.append(rec)
        written.append(rec)
        shard, shard_fail, shard_start = None, [], stop

    try:
        if h5 is not None:  # samples of kept shards go into HDF5 from the tars, not the tree
            for rec in kept:
                with open(out / rec["url"], "rb") as f:
                    for sample in iter_tar(f, rec["url"]):
                        key = sample.pop("__key__")
                        h5.add(key, list(sample.items()))
        tasks = [(i, str(src), key, listed, cfg.image_size, cfg.image_format, seed,
                  cfg.image_layout)
                 for i, (key, listed) in enumerate(items) if i >= start]
        results = map_objects(_encode_task, tasks, executor, ordered=True)  # deterministic
        for index, key, fields, pairs, reason in results:
            if fields is None:
                failures.append({"split": split, "synset": key.synset, "model": key.model,
                                 "reason": reason})
                shard_fail.append(failures[-1])
                summary.failed += 1
                log(f"skipped: {reason}")
            else:
                skey = sample_key(key.synset, key.model)
                if want_tar:
                    if shard is not None and cfg.maxsize and closed_size(
                            shard.size + sample_tar_size(skey, fields)) > cfg.maxsize:
                        finish(index)
                    if shard is None:
                        shard = TarShard(out / shard_name(split, len(records)))
                    shard.add(skey, fields, key.synset, pairs)
                    if cfg.maxcount and shard.samples >= cfg.maxcount:
                        finish(index + 1)  # at once: an interruption loses no full shard
                if h5 is not None:
                    h5.add(skey, fields)
                summary.written += 1
            bar.set_postfix(failed=summary.failed)
            bar.update()
        if shard is not None:
            finish(len(items))
        if h5 is not None:
            h5_totals = h5.close(cfg.to_json(), str(src))
            h5 = None
    finally:
        bar.close()
        if shard is not None:
            shard.abort()
        if h5 is not None:
            h5.abort()
        if results is not None:
            results.close()  # stops the workers of an interrupted run
    doc = build_manifest(split, records, cfg.to_json(), str(src), h5_name,
                         totals=records if want_tar else [h5_totals])
    layout.atomic_write_bytes(man_path, (json.dumps(doc, indent=1) + "\n").encode())
    if prog is not None:
        prog_path.unlink(missing_ok=True)
    for rec in written:  # a reader on this machine need not hash them again (storage.verified)
        verified.remember_file(out / rec["url"], rec["sha256"])
    summary.shards = len(records)
    summary.bytes = sum(r["bytes"] for r in records)
    summary.pairs = doc["pairs"]
    return summary, failures


def generation_seed(src: Path) -> int:
    """The ``--seed`` of the `vipc generate` run that made ``src`` (its ``generate.json``):
    the seed of the sensor streams, stored with depth maps.

    Raises:
        ValueError: ``src`` is not a tree of `vipc generate` (the public release has no depth
            maps), or its ``generate.json`` is unreadable.
    """
    path = src / "generate.json"
    if not path.is_file():
        raise ValueError(f"{src}: --depth needs the depth maps of a `vipc generate` tree "
                         f"(ShapeNetViPC-View/<synset>/<model>/depth/, recorded in "
                         f"generate.json); this tree has no generate.json (the public "
                         f"ShapeNet-ViPC release has no depth maps)")
    try:
        return int(json.loads(path.read_text())["config"]["seed"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: unreadable ({type(e).__name__}: {e})") from None


def shard_tree(src, out, cfg: ShardConfig, workers: int = 1, progress: bool = True,
               log=None, executor: Executor | None = None, staging=None) -> Summary:
    """Shard every split of the tree ``src`` into ``out``.

    ``executor`` reads and encodes the objects (default: ``workers`` local processes; with
    Ray, ``src`` must be a path every node sees); the shards are written here, in order. ``out``
    may be an fsspec URL (``s3://bucket/shards``, ``gs://...``, ``memory://...``; the user's
    fsspec backend): the shards are then made in the local folder ``staging`` (default under
    ``~/.cache/vipc/staging``, where a rerun resumes), each uploaded once complete, and a
    split's manifest last (see :class:`vipcdata.storage.remote.RemoteOutput`). Objects that
    cannot be read are reported (one ``log`` line each, default stderr) and listed in
    ``out/failures.jsonl``; the run goes on.
    """
    if log is None:
        from tqdm import tqdm

        def log(msg):  # above the progress bar, not through it
            tqdm.write(msg, file=sys.stderr)
    src = Path(src).resolve()
    seed = generation_seed(src) if cfg.depth else None
    splits = split_items(src, cfg.split, log)  # a bad split list is refused before any output
    executor = executor or Executor(workers=workers)
    remote = RemoteOutput(str(out), staging) if is_url(out) else None
    out = remote.staging if remote else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    summary = Summary()
    for split, items in splits.items():
        if cfg.order == "shuffled":
            items = shuffled_order(split, items)
        s, fails = _shard_split(src, out, split, items, cfg, executor, progress, log,
                                remote.upload if remote else None, seed)
        if remote:
            remote.commit_split(split)
        summary.splits.append(s)
        summary.failures += fails
    layout.atomic_write_bytes(out / "failures.jsonl", "".join(
        json.dumps(f) + "\n" for f in summary.failures).encode())
    if remote:
        remote.upload(out / "failures.jsonl")
    summary.seconds = time.perf_counter() - t0
    for line in summary.lines():
        log(line)
    return summary
