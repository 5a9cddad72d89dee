"""`vipc shard`: a ShapeNet-ViPC-layout tree -> WebDataset tar shards (and/or HDF5) per split.

One sample per object holds all its views (:mod:`vipcdata.storage.codec`). Shards are named
``<split>-%06d.tar``, written under a temporary name and renamed when complete; a manifest per split
(``<split>.json``, also a wids shard index) lists shard names, sample and pair counts, sha256 and
categories. Output is byte-identical for the same input and options (fixed member order, mtime,
owner; deterministic PNG/npy/JSON encoding), whatever the worker count.

Resuming: after each finished shard a line goes to ``<split>.progress.jsonl``; a rerun with the
same options keeps the shards listed there (checked by size) and continues with the next object.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import tarfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .. import layout
from ..executors import Executor, map_objects
from . import codec
from .remote import RemoteOutput, is_url
from .tree import SplitSpec, TreeError, read_object, split_items

MANIFEST_SCHEMA = "vipc-shards"
MANIFEST_VERSION = 1
BLOCK = tarfile.BLOCKSIZE


class ShardError(ValueError):
    """A shard is missing, truncated or corrupt (the message names it)."""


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
            ~4.7x the bytes; WebDataset only), see docs/FORMAT.md.
        split: which objects/views go into which split.
        depth: also store every view's depth map (trees of `vipc generate` only; for sensor
            partials at load time, ``PairConfig.sensor``).
    """

    formats: tuple = ("webdataset",)
    maxsize: int = 10 ** 9
    maxcount: int = 0
    image_size: int = 224
    image_format: str = "png"
    split: SplitSpec = field(default_factory=SplitSpec)
    depth: bool = False

    def __post_init__(self):
        bad = set(self.formats) - {"webdataset", "hdf5"}
        if bad or not self.formats:
            raise ValueError(f"formats must be webdataset and/or hdf5, got {self.formats}")
        if self.maxsize < 0 or self.maxcount < 0 or self.image_size < 0:
            raise ValueError("maxsize, maxcount and image_size must be >= 0")
        if self.image_format not in codec.IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {codec.IMAGE_FORMATS}, got "
                             f"{self.image_format!r}")
        if self.image_format == "raw" and "hdf5" in self.formats:
            raise ValueError("image_format 'raw' is for WebDataset shards only (HDF5 keeps PNG)")

    def to_json(self) -> dict:
        d = asdict(self)
        d["formats"] = list(self.formats)
        d["split"] = self.split.to_json()
        if not self.depth:  # absent, as in shards made before depth maps could be stored
            del d["depth"]
        # Sample layouts have changed: shards of another one are not resumed.
        d["sample_schema_version"] = sample_schema(self.image_format)
        return d


def sample_schema(image_format: str) -> int:
    """The object-sample schema version that ``image_format`` writes."""
    return codec.RAW_SCHEMA_VERSION if image_format == "raw" else codec.SCHEMA_VERSION


def shard_name(split: str, index: int) -> str:
    return f"{split}-{index:06d}.tar"


def member_size(payload_len: int) -> int:
    """Bytes a member takes in a ustar/pax tar: header + payload padded to 512."""
    return BLOCK + -(-payload_len // BLOCK) * BLOCK


def sample_tar_size(key: str, fields) -> int:
    """Bytes a sample adds to a tar (names over 100 characters: a pax header, counted as three
    more blocks, an upper bound)."""
    total = 0
    for name, data in fields:
        member = f"{key}.{name}"
        total += member_size(len(data)) + (0 if len(member) <= 100 else 3 * BLOCK)
    return total


def _closed_size(size: int) -> int:
    """Size of a tar once closed: two zero blocks, padded to a whole record."""
    return -(-(size + 2 * BLOCK) // tarfile.RECORDSIZE) * tarfile.RECORDSIZE


class _HashingFile:
    """Write-through file wrapper that hashes and counts what is written."""

    def __init__(self, f):
        self._f, self.sha = f, hashlib.sha256()
        self.size = 0

    def write(self, data):
        self.sha.update(data)
        self.size += len(data)
        return self._f.write(data)

    def tell(self):
        return self.size


class TarShard:
    """One tar shard being written to ``.<name>.tmp`` (deterministic headers)."""

    def __init__(self, path: Path):
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp")
        self._file = open(self.tmp, "wb")
        self._hash = _HashingFile(self._file)
        self._tar = tarfile.open(fileobj=self._hash, mode="w", format=tarfile.PAX_FORMAT)
        self.samples = self.pairs = 0
        self.categories: dict[str, list[int]] = {}

    def add(self, key: str, fields, synset: str, pairs: int) -> None:
        import io

        for name, data in fields:
            info = tarfile.TarInfo(f"{key}.{name}")
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            self._tar.addfile(info, io.BytesIO(data))
        self.samples += 1
        self.pairs += pairs
        counts = self.categories.setdefault(synset, [0, 0])
        counts[0] += 1
        counts[1] += pairs

    @property
    def size(self) -> int:
        return self._hash.size

    def close(self) -> dict:
        """Finish, rename into place, return the manifest record."""
        self._tar.close()
        self._file.close()
        os.replace(self.tmp, self.path)
        return {"url": self.path.name, "nsamples": self.samples, "pairs": self.pairs,
                "bytes": self._hash.size, "sha256": self._hash.sha.hexdigest(),
                "categories": {k: self.categories[k] for k in sorted(self.categories)}}

    def abort(self) -> None:
        self._tar.close()
        self._file.close()
        self.tmp.unlink(missing_ok=True)


_ZERO_BLOCK = bytes(BLOCK)


class MappedTar:
    """A read-only stream over a memory-mapped local shard: :func:`iter_tar` gets payloads of
    ``zero_copy`` bytes or more as memoryviews into the page cache (no copy, no fresh memory to
    fault in; pages a loader never touches, e.g. unused raw views, are never read), smaller
    reads as bytes. Views keep the mapping alive after :meth:`close`."""

    def __init__(self, path, zero_copy: int = 1 << 16):
        import mmap

        with open(path, "rb") as f:
            self._view = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
        self._pos, self.zero_copy = 0, zero_copy

    def read(self, n: int = -1):
        start = self._pos
        end = len(self._view) if n < 0 else min(start + n, len(self._view))
        self._pos = end
        chunk = self._view[start:end]
        return chunk if end - start >= self.zero_copy else chunk.tobytes()

    def tell(self) -> int:
        return self._pos

    @property
    def view(self) -> memoryview:
        """The whole mapped file."""
        return self._view

    def close(self) -> None:
        self._view = memoryview(b"")


def _read_exact(stream, n: int) -> bytes:
    data = stream.read(n)
    while len(data) < n:  # raw streams may return short reads
        more = stream.read(n - len(data))
        if not more:
            break
        data += more
    return data


def _tar_number(field: bytes) -> int:
    if field[:1] and field[0] & 0x80:  # base-256 (GNU) for sizes >= 8 GiB
        return int.from_bytes(field[1:], "big")
    return int(field.rstrip(b"\0 ").strip() or b"0", 8)


def _header_ok(header: bytes) -> bool:
    stored = _tar_number(header[148:156])
    return stored == sum(header) - sum(header[148:156]) + 8 * 32


def _pax_path(payload: bytes) -> str | None:
    for rec in payload.decode("utf-8", "replace").splitlines():
        _, _, kv = rec.partition(" ")
        if kv.startswith("path="):
            return kv[5:]
    return None


def iter_tar(stream, url: str):
    """Samples ({field: bytes, "__key__": key}) of a tar stream, grouped by key.

    A small reader of its own (ustar, pax and GNU long names; headers checksummed): Python's
    tarfile costs ~0.1 ms per member, a tenth of a training pair's budget. Member
    ``<dir>/<stem>.<suffix>`` has key ``<dir>/<stem>`` (WebDataset's rule: the first dot).

    Raises:
        ShardError: the tar is truncated or a header is corrupt (names ``url``).
    """
    current: dict = {}
    long_name = None
    offset = 0
    while True:
        header = _read_exact(stream, BLOCK)
        if len(header) < BLOCK:
            raise ShardError(f"{url}: truncated shard (ends at byte {offset + len(header)} "
                             f"without an end-of-archive block)")
        if header == _ZERO_BLOCK:
            break
        try:
            ok = _header_ok(header)
            size = _tar_number(header[124:136])
        except ValueError:
            ok = False
        if not ok:
            raise ShardError(f"{url}: corrupt shard (bad tar header at byte {offset})")
        payload = _read_exact(stream, size)
        pad = _read_exact(stream, -size % BLOCK)
        if len(payload) < size or len(pad) < -size % BLOCK:
            raise ShardError(f"{url}: truncated shard (member at byte {offset} cut short)")
        offset += BLOCK + size + len(pad)
        kind = header[156:157]
        if kind == b"x":
            long_name = _pax_path(payload)
            continue
        if kind == b"L":
            long_name = payload.rstrip(b"\0").decode("utf-8", "replace")
            continue
        if kind not in (b"0", b"\0", b"7"):  # directories, links, global headers
            long_name = None
            continue
        name = long_name
        long_name = None
        if name is None:
            name = header[:100].rstrip(b"\0").decode("utf-8", "replace")
            if header[257:262] == b"ustar" and header[345:500].strip(b"\0"):
                name = header[345:500].rstrip(b"\0").decode("utf-8", "replace") + "/" + name
        prefix, _, base = name.rpartition("/")
        stem, dot, suffix = base.partition(".")
        if not dot:
            continue
        key = f"{prefix}/{stem}" if prefix else stem
        if current and current["__key__"] != key:
            yield current
            current = {}
        current["__key__"] = key
        current[suffix] = payload
    if current:
        yield current


def sha256_file(path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while data := f.read(chunk):
            h.update(data)
    return h.hexdigest()


def read_manifest(path, read=None) -> dict:
    """Load and check a ``<split>.json`` manifest: a local path, or any URL that
    :mod:`vipcdata.storage.fetch` reads (``file://``, ``http(s)://``, fsspec schemes), with the
    retries of ``read`` (a :class:`vipcdata.storage.fetch.ReadConfig`, default its defaults)."""
    from .fetch import ReadConfig, local_path, read_bytes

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


def _category_table(records) -> dict:
    cats: dict[str, list[int]] = {}
    for rec in records:
        for syn, (n, p) in rec["categories"].items():
            c = cats.setdefault(syn, [0, 0])
            c[0] += n
            c[1] += p
    return {s: {"name": layout.CATEGORY_NAMES.get(s, s), "samples": n, "pairs": p}
            for s, (n, p) in sorted(cats.items())}


def manifest(split: str, records: list, cfg: ShardConfig, src: str, hdf5: str | None,
             totals: list | None = None) -> dict:
    """The ``<split>.json`` document (a wids ``shardlist`` with vipc extras).

    ``records`` are the tar shards; counts come from ``totals`` (records with ``nsamples``,
    ``pairs``, ``categories``), by default the shards themselves.
    """
    totals = records if totals is None else totals
    return {
        "__kind__": "wids-shard-index-v1", "wids_version": 1, "name": split,
        "schema": MANIFEST_SCHEMA, "schema_version": MANIFEST_VERSION,
        "sample_schema_version": sample_schema(cfg.image_format),
        "samples": sum(r["nsamples"] for r in totals),
        "pairs": sum(r["pairs"] for r in totals),
        "categories": _category_table(totals),
        "shardlist": [{k: r[k] for k in ("url", "nsamples", "pairs", "bytes", "sha256",
                                         "categories")} for r in records],
        "hdf5": hdf5, "source": src, "config": cfg.to_json(),
    }


def _encode_task(args):
    """Worker: read + encode one object; returns (index, key, fields | None, reason)."""
    index, root, key, listed, image_size, image_format, seed = args
    try:
        obj = read_object(root, key, listed, image_size, depth=seed is not None)
        return index, key, codec.encode_object(obj, image_format, seed), \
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


def _check_config(path: Path, record: dict, cfg: ShardConfig) -> None:
    old = record.get("config", {})
    if old != cfg.to_json():
        diff = sorted(k for k in cfg.to_json() if old.get(k) != cfg.to_json()[k])
        raise ValueError(f"{path} was written with other options ({', '.join(diff)} differ); "
                         f"use another --out or the same options")


def _load_progress(path: Path, cfg: ShardConfig, out: Path, log) -> list[dict]:
    """Finished shards of an interrupted run, in order, each still on disk with its size."""
    if not path.is_file():
        return []
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    if not lines:
        return []
    _check_config(path, lines[0], cfg)
    kept = []
    for rec in lines[1:]:
        p = out / rec["url"]
        if not p.is_file() or p.stat().st_size != rec["bytes"] or \
                rec["objects"][0] != (kept[-1]["objects"][1] if kept else 0):
            log(f"resume: {p.name} missing or changed; rewriting from there")
            break
        kept.append(rec)
    return kept


class _Progress:
    """Appends finished-shard records to ``<split>.progress.jsonl``."""

    def __init__(self, path: Path, cfg: ShardConfig, kept: list):
        self.path = path
        lines = [json.dumps({"config": cfg.to_json()})] + [json.dumps(r) for r in kept]
        layout.atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())

    def add(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())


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
        _check_config(man_path, done, cfg)
        complete = all((out / r["url"]).is_file() and (out / r["url"]).stat().st_size ==
                       r["bytes"] for r in (done["shardlist"] if want_tar else []))
        if complete and (not h5_name or (out / h5_name).is_file()):
            summary.skipped, summary.shards = True, len(done["shardlist"])
            return summary, failures
    prog_path = out / f"{split}.progress.jsonl"
    kept = _load_progress(prog_path, cfg, out, log) if want_tar else []
    prog = _Progress(prog_path, cfg, kept) if want_tar else None
    records = list(kept)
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
        shard, shard_fail, shard_start = None, [], stop

    try:
        if h5 is not None:  # samples of kept shards go into HDF5 from the tars, not the tree
            for rec in kept:
                with open(out / rec["url"], "rb") as f:
                    for sample in iter_tar(f, rec["url"]):
                        key = sample.pop("__key__")
                        h5.add(key, list(sample.items()))
        tasks = [(i, str(src), key, listed, cfg.image_size, cfg.image_format, seed)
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
                skey = codec.sample_key(key.synset, key.model)
                if want_tar:
                    if shard is not None and cfg.maxsize and _closed_size(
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
    doc = manifest(split, records, cfg, str(src), h5_name,
                   totals=records if want_tar else [h5_totals])
    layout.atomic_write_bytes(man_path, (json.dumps(doc, indent=1) + "\n").encode())
    if prog is not None:
        prog_path.unlink(missing_ok=True)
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
