"""Loaders: a streaming dataset over WebDataset shards and a map-style one over HDF5.

:class:`ShardStream` (a torch ``IterableDataset``; use it with ``DataLoader(batch_size=None)``,
see :func:`make_loader`) runs, inside each DataLoader worker, small stages in the WebDataset
style::

    reader plan (rank x worker) -> read tar samples -> decode objects -> expand into pair specs
    -> shuffle buffer -> materialise pairs -> collate -> batch transforms (augmentations)

Image realism (:mod:`vipcdata.streaming.realism`) at the head of the transforms runs inside
collation instead, on each pair's uint8 image as it is composited; when it is all there is, the
batches can travel as uint8.

Reading: shards are opened by :func:`vipcdata.storage.fetch.open_shard` (local files
memory-mapped, HTTP and fsspec URLs streamed with retries), their bytes checked against the
manifest's size and sha256 as they pass (``StreamConfig.read``).

Distribution: the manifest's shard list is permuted per epoch (seed, epoch) and laid end to end;
the S = world_size x num_workers readers each take a contiguous 1/S of its samples (a reader
reads only the shards its range covers, at most two of them partly). So ranks and workers see disjoint
objects, whatever the number of shards.

Epoch modes (:class:`StreamConfig` ``mode``):

* ``exact`` (default, for DDP): every rank yields ``floor(pairs / (world_size * batch_size))``
  full batches per epoch, split among its workers in DataLoader round-robin order. A worker whose
  range holds fewer pairs than its quota goes over its range again (new shuffle and image views):
  it REPEATS; pairs left over once every quota is met are DROPPED (at most about one batch per
  worker plus the rounding of the ranges). No rank waits for another: no DDP hang.
* ``once``: every pair exactly once per epoch over all ranks and workers (also with fewer samples
  than ranks x workers: the extra readers yield nothing), the last batch of each worker may be short
  and ranks may differ by a batch or so (evaluation).
* ``resampled``: shards drawn with replacement, endless (or ``epoch_batches`` per rank).

Shuffling is seeded by (seed, epoch): call :meth:`ShardStream.set_epoch` before each epoch (it
reaches persistent DataLoader workers, the default of :func:`make_loader`); resume with
``set_epoch(epoch, step)``, which skips the first ``step`` batches of that epoch cheaply (no image
is decoded for them) and then yields exactly what the uninterrupted run would have.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import gc
import json
import os
import sys
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from .. import layout
from ..storage.codec import SampleError, decode_sample, key_synset
from ..storage.fetch import ReadConfig, join_url, open_shard
from ..storage.errors import ShardError
from ..storage.manifest import read_manifest
from ..storage.tar_reader import iter_tar
from .pairs import (
    PairConfig,
    collate_pairs,
    derive_seed,
    expand,
    to_float,
    transport_fields,
)
from .realism import PairRealism
from .transport import SlotArena, layout_bytes

MODES = ("exact", "once", "resampled")


@dataclass(frozen=True)
class StreamConfig:
    """Options of :class:`ShardStream`.

    Attributes:
        batch_size: pairs per batch (per rank).
        mode: ``exact``, ``once`` or ``resampled`` (module docstring).
        shuffle: permute shards per epoch and shuffle pairs through a buffer.
        buffer: pair shuffle buffer per worker (pairs wait as specs; each object's decoded views
            are kept only until its last waiting pair takes them).
        seed: base seed of every random choice (shard order, image views, resampling, buffers,
            transforms).
        epoch_batches: ``resampled`` mode: batches per rank per epoch (0: endless).
        drop_last: ``once`` mode: drop each worker's short last batch.
        errors: ``raise`` (default) or ``warn``: print one line naming the shard/sample, skip it,
            go on. With ``warn`` a shard's samples are held back until its bytes are verified
            (memory: about one shard per worker when remote; views of the file when local), so a
            skipped shard gives no pair at all; each skip is an event
            (:meth:`ShardStream.drain_skipped`). ``exact`` counts still hold: the batches per
            rank are fixed by the manifest, and a worker whose range lost pairs fills its quota
            by going over its remaining pairs again (none left: the next reader's range).
        pairs: pairing and preprocessing (:class:`vipcdata.pairs.PairConfig`).
        transforms: batch transforms ``f(batch, generator) -> batch`` run in the worker after
            collation, e.g. :class:`vipcdata.augment.Mixup`; the generator is seeded per batch.
            Leading realism transforms (:class:`vipcdata.streaming.realism.PairRealism`) run
            inside collation on uint8 images instead (the same draws, the same images to within
            uint8 rounding), the others after it.
        categories: keep only these categories (names or synset ids; empty: all). With a
            manifest, counts, the rank/worker split and ``exact`` quotas follow the kept samples.
        image_dtype: ``float32`` (the contract) or ``uint8`` (the transport form of
            :func:`vipcdata.pairs.collate_pairs`, converted by :func:`vipcdata.pairs.to_float`;
            what :func:`make_loader` uses between processes). ``uint8`` cannot be combined with
            ``transforms`` other than realism ones.
        read: how shards are fetched and verified (:class:`vipcdata.storage.fetch.ReadConfig`:
            size and sha256 checks, retries, local cache).
    """

    batch_size: int = 32
    mode: str = "exact"
    shuffle: bool = True
    buffer: int = 512
    seed: int = 0
    epoch_batches: int = 0
    drop_last: bool = False
    errors: str = "raise"
    pairs: PairConfig = field(default_factory=PairConfig)
    transforms: tuple = ()
    image_dtype: str = "float32"
    categories: tuple = ()
    read: ReadConfig = field(default_factory=ReadConfig)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.errors not in ("raise", "warn"):
            raise ValueError("errors must be 'raise' or 'warn'")
        if self.image_dtype not in ("float32", "uint8"):
            raise ValueError("image_dtype must be 'float32' or 'uint8'")
        if self.image_dtype == "uint8" and self.transforms and \
                not PairRealism.handles(self.transforms):
            raise ValueError("batch transforms other than image realism need float32 images "
                             "(image_dtype='float32')")
        if self.batch_size < 1 or self.buffer < 0 or self.epoch_batches < 0:
            raise ValueError("batch_size must be >= 1, buffer and epoch_batches >= 0")


@dataclass(frozen=True)
class ShardInfo:
    """One shard: a URL (path, ``file://``, ``http(s)://``, an fsspec scheme, ``pipe:``), its
    counts if known, and the manifest's size and sha256 (checked as it streams) if known."""

    url: str
    samples: int | None = None
    pairs: int | None = None
    bytes: int | None = None
    sha256: str | None = None


def shards_from_manifest(path, shard_url: str | None = None,
                         keep: frozenset | None = None, manifest: dict | None = None,
                         read: ReadConfig | None = None) -> list[ShardInfo]:
    """Shards of a ``<split>.json`` manifest (a local path or any URL, see
    :mod:`vipcdata.storage.fetch`).

    Args:
        shard_url: template for the shard URLs, e.g. ``pipe:aws s3 cp s3://b/vipc/{name} -``;
            default: next to the manifest (relative to its URL).
        keep: synsets to keep: counts are those of the kept samples, shards without any left
            out (never fetched).
        manifest: the manifest already read from ``path`` (not read again).
        read: retries for reading the manifest.
    """
    m = manifest if manifest is not None else read_manifest(path, read)
    if keep is not None:
        layout.missing_categories(keep, m["categories"], str(path))
    base = str(path)
    out = []
    for rec in m["shardlist"]:
        url = shard_url.format(name=rec["url"]) if shard_url else join_url(base, rec["url"])
        check = dict(bytes=rec.get("bytes"), sha256=rec.get("sha256"))
        if keep is None:
            out.append(ShardInfo(url, rec["nsamples"], rec.get("pairs"), **check))
            continue
        kept = [c for syn, c in rec["categories"].items() if syn in keep]
        if kept:
            out.append(ShardInfo(url, sum(c[0] for c in kept), sum(c[1] for c in kept),
                                 **check))
    return out


def reader_segments(shards: list[ShardInfo], order, reader: int, readers: int,
                    wrap: bool = True):
    """The samples of one reader (of S = ranks x workers): [(shard index, start, stop)] over
    the shards laid end to end in ``order``, reader k taking samples [k M / S, (k + 1) M / S).
    With fewer samples than readers, reader k takes sample k mod M when ``wrap`` (exact mode
    needs data in every reader), else sample k for k < M and nothing for the other readers
    (every sample exactly once)."""
    counts = [shards[j].samples for j in order]
    total = sum(counts)
    if total == 0 or (not wrap and reader >= total):
        return []
    if total < readers:
        lo = reader % total
        hi = lo + 1
    else:
        lo, hi = reader * total // readers, (reader + 1) * total // readers
    segs, pos = [], 0
    for j, n in zip(order, counts):
        a, b = max(lo, pos), min(hi, pos + n)
        if a < b:
            segs.append((j, a - pos, b - pos))
        pos += n
    return segs


def check_depth(shard_config: dict, where, pairs: PairConfig) -> None:
    """Refuse a sensor (``pairs.sensor``) on shards written without depth maps, before any is
    read (``shard_config``: the ``vipc shard`` options of a manifest or HDF5 file)."""
    if pairs.sensor is not None and not shard_config.get("depth"):
        raise ValueError(f"{where}: these shards hold no depth maps, which PairConfig.sensor "
                         f"needs: re-shard the tree with `vipc shard --depth`")


def _warn(msg: str) -> None:
    print(f"vipcdata.loaders: {msg}", file=sys.stderr)


def read_segment(info: ShardInfo, start: int = 0, stop: int | None = None,
                 keep: frozenset | None = None, read: ReadConfig = ReadConfig(),
                 hold: bool = False):
    """Raw samples [start, stop) of one shard (stop None: to the end); with ``keep``, of its
    samples of those synsets (the others are passed over undecoded). Opened by
    :func:`vipcdata.storage.fetch.open_shard`: a local file is memory-mapped (large payloads
    are views into the page cache), a remote one streamed with retries; the bytes are hashed
    as they pass and checked against the manifest's size and sha256 once the shard ends.

    A shard read to its end is verified before the generator finishes (its samples were
    already yielded: a stream that must not use unverified bytes passes ``hold``); one left
    early (``stop``) is verified by the reader whose range holds its end, unless ``hold``
    or the cache needs its whole bytes: then the rest is read too.

    Args:
        hold: keep the samples back until the shard is verified (a shard that fails gives
            none).

    Raises:
        ShardError: missing, unreadable, truncated (fewer samples or bytes than the manifest
            says), corrupt (a bad tar header, a sha256 that differs).
    """
    # A range that ends inside the shard is checked by the reader whose range holds the end:
    # not hashed here unless held back or cached (both read the whole shard).
    partial = stop is not None and info.samples is not None and stop < info.samples
    stream = open_shard(info.url, info.bytes, None if partial and not hold and not
                        read.cache_dir else info.sha256, read)
    held = [] if hold and stream.verifies else None
    n = 0
    try:
        ended = True
        for sample in iter_tar(stream, info.url):
            if keep is not None and key_synset(sample["__key__"]) not in keep:
                continue
            if stop is not None and n >= stop:
                ended = False
                break
            if n >= start:
                if held is None:
                    yield sample
                else:
                    held.append(sample)
            n += 1
        else:
            expected = info.samples if stop is None else stop
            if expected is not None and n < expected:
                raise ShardError(f"{info.url}: ends after {n} samples, the manifest lists "
                                 f"{info.samples} (truncated?)")
        if ended or held is not None or stream.caching:
            stream.finish()
        if held:
            yield from held
    finally:
        stream.close()


def shuffled(items, bufsize: int, rng: np.random.Generator):
    """WebDataset-style shuffle buffer: yield a random element once ``bufsize`` are waiting."""
    buf: list = []
    for x in items:
        buf.append(x)
        if len(buf) >= bufsize:
            j = int(rng.integers(len(buf)))
            buf[j], buf[-1] = buf[-1], buf[j]
            yield buf.pop()
    while buf:
        j = int(rng.integers(len(buf)))
        buf[j], buf[-1] = buf[-1], buf[j]
        yield buf.pop()


def dist_info(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """(rank, world size): explicit values, else torch.distributed, else RANK / WORLD_SIZE."""
    if rank is not None and world_size is not None:
        return rank, world_size
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class ShardStream(IterableDataset):
    """Batches of training pairs streamed from WebDataset shards.

    Args:
        source: a manifest (``<split>.json``: a path or a URL, ``file://``, ``http(s)://``,
            fsspec schemes; its shards resolve next to it, and their size and sha256 are
            checked as they stream) or a list of shard URLs (``exact``/``once`` then need
            counts: pass a manifest, or :class:`ShardInfo` objects with ``samples``).
        config: :class:`StreamConfig`.
        rank, world_size: override torch.distributed / the environment.
        shard_url: URL template for the manifest's shards (:func:`shards_from_manifest`).

    Yields:
        dict batches (THE CONTRACT, :mod:`vipcdata.pairs`).
    """

    def __init__(self, source, config: StreamConfig = StreamConfig(), rank: int | None = None,
                 world_size: int | None = None, shard_url: str | None = None):
        super().__init__()
        from ..storage.tree import resolve_categories

        self.keep = frozenset(resolve_categories(config.categories)) if config.categories \
            else None
        if isinstance(source, (str, Path)):
            manifest = read_manifest(source, config.read)
            self.shards = shards_from_manifest(source, shard_url, self.keep, manifest)
            check_depth(manifest["config"], source, config.pairs)
        else:
            self.shards = [s if isinstance(s, ShardInfo) else ShardInfo(str(s)) for s in source]
        if not self.shards:
            raise ValueError(f"{source}: no shards" + (f" with categories {sorted(self.keep)}"
                                                       if self.keep else ""))
        self.config = config
        self.rank, self.world_size = dist_info(rank, world_size)
        counted = all(s.samples is not None for s in self.shards)
        if config.mode in ("exact", "once") and not counted:
            raise ValueError(f"mode {config.mode!r} needs per-shard sample counts: give a "
                             f"manifest (or ShardInfo with samples), or use mode='resampled'")
        if config.mode == "exact" and any(s.pairs is None for s in self.shards):
            raise ValueError("mode 'exact' needs per-shard pair counts: give a manifest")
        # Epoch and resume step in shared memory: persistent DataLoader workers see set_epoch.
        self._state = torch.zeros(2, dtype=torch.int64).share_memory_()
        self.arena = None  # a SlotArena for uint8 transport batches (make_loader sets it)
        # Skipped shards (errors="warn"), from whichever process read them: see drain_skipped.
        import multiprocessing

        self._events = multiprocessing.get_context().SimpleQueue()
        self._bad: set = set()  # (epoch, url) found bad by this process: not read again

    def drain_skipped(self) -> list[dict]:
        """The shards skipped (``errors="warn"``) since the last call, by this rank's workers
        or this process: ``{"shard", "reason", "epoch", "rank", "samples_lost",
        "pairs_lost"}`` each, one per reader that met the shard (the losses are those of its
        range: summed, the epoch's)."""
        out = []
        while not self._events.empty():
            out.append(self._events.get())
        return out

    @property
    def epoch(self) -> int:
        return int(self._state[0])

    @property
    def start_step(self) -> int:
        return int(self._state[1])

    def set_epoch(self, epoch: int, step: int = 0) -> None:
        """Use epoch ``epoch``'s shuffle; start after its first ``step`` batches (resume).
        Works with persistent DataLoader workers too."""
        self._state[0], self._state[1] = int(epoch), int(step)

    def with_config(self, **changes) -> "ShardStream":
        """A copy with some :class:`StreamConfig` fields changed (same shards, rank, epoch)."""
        other = copy.copy(self)
        other.config = dataclasses.replace(self.config, **changes)
        other.arena = None  # slots serve one DataLoader's workers
        return other

    @property
    def batches_per_epoch(self) -> int:
        """Batches per rank per epoch (``exact``; ``resampled`` with ``epoch_batches``)."""
        cfg = self.config
        if cfg.mode == "exact":
            pairs = sum(s.pairs for s in self.shards)
            return pairs // (self.world_size * cfg.batch_size)
        if cfg.mode == "resampled" and cfg.epoch_batches:
            return cfg.epoch_batches
        raise TypeError(f"mode {cfg.mode!r} has no fixed number of batches per epoch")

    def __len__(self) -> int:
        """Batches this rank yields in the current (possibly resumed) epoch."""
        return max(0, self.batches_per_epoch - self.start_step)

    # -- stages -----------------------------------------------------------------------------

    def _objects(self, epoch: int, reader: int, readers: int, worker_seed: int):
        """Decoded object samples of one reader for one pass (``exact``/``once``) or endlessly
        (``resampled``)."""
        cfg = self.config
        if cfg.mode == "resampled":
            rng = np.random.default_rng(worker_seed)
            empty = 0  # consecutive draws without a sample (errors="warn" on broken shards)
            while empty < 10 * len(self.shards):
                got = False
                for sample in self._read(self.shards[int(rng.integers(len(self.shards)))], 0,
                                         None, epoch):
                    got = True
                    yield sample
                empty = 0 if got else empty + 1
            raise ShardError(f"rank {self.rank}: {empty} shard draws in a row gave no sample")
        order = (np.random.default_rng(derive_seed(cfg.seed, epoch, "shards"))
                 .permutation(len(self.shards)) if cfg.shuffle else np.arange(len(self.shards)))
        for j, a, b in reader_segments(self.shards, order, reader, readers,
                                       wrap=cfg.mode == "exact"):
            yield from self._read(self.shards[j], a, b, epoch)

    def _read(self, info: ShardInfo, start: int, stop: int | None, epoch: int):
        warn = self.config.errors == "warn"
        if (epoch, info.url) in self._bad:  # exact mode's further rounds: known bad, not refetched
            return
        got = 0
        try:
            for raw in read_segment(info, start, stop, self.keep, self.config.read, hold=warn):
                got += 1
                try:
                    yield decode_sample(raw, info.url)
                except SampleError as e:
                    if not warn:
                        raise
                    _warn(f"skipped: {e}")
        except ShardError as e:
            if not warn:
                raise
            self._bad.add((epoch, info.url))
            self._skipped(info, start, stop, got, e, epoch)

    def _skipped(self, info: ShardInfo, start: int, stop: int | None, got: int,
                 error: ShardError, epoch: int) -> None:
        """Report a shard given up: one line, one event with what this reader lost."""
        total = info.samples
        if total is None:
            lost, pairs = None, None
        else:
            lost = max(0, (total if stop is None else stop) - start - got)
            pairs = None if info.pairs is None else (
                info.pairs if lost == total else round(info.pairs * lost / max(total, 1)))
        counts = f"; {lost} samples ({pairs} pairs) of it lost" if lost is not None else ""
        _warn(f"skipped shard {error}{counts}")
        self._events.put({"shard": info.url, "reason": str(error), "epoch": epoch,
                          "rank": self.rank, "samples_lost": lost, "pairs_lost": pairs})

    def _specs(self, epoch: int, reader: int, readers: int, logical: int):
        """Pair specs after the shuffle buffer; ``exact`` mode cycles its range endlessly. A
        range with nothing readable left (its shards skipped, ``errors="warn"``) is replaced by
        the next reader's range, and so on: the quota is filled from pairs other readers see
        too, rather than stop one rank (and hang the others)."""
        cfg = self.config
        source = reader  # whose range this round goes over
        for rnd in range(sys.maxsize):
            base = (cfg.seed, epoch, self.rank, logical, rnd)
            rng = np.random.default_rng(derive_seed(*base, "buffer"))
            produced = False

            def specs():
                nonlocal produced
                for obj in self._objects(epoch, source, readers, derive_seed(*base, "resample")):
                    produced = True
                    yield from expand(obj, cfg.pairs, derive_seed(cfg.seed, epoch, rnd, obj.key))

            stream = specs()
            yield from shuffled(stream, cfg.buffer, rng) if cfg.shuffle and cfg.buffer > 1 \
                else stream
            if cfg.mode != "exact":
                return
            if not produced:
                source = (source + 1) % readers
                if source == reader:
                    raise ShardError(f"rank {self.rank} worker {logical}: no readable samples "
                                     f"in any shard to fill its quota")

    def __iter__(self):
        cfg = self.config
        info = get_worker_info()
        workers, phys = (info.num_workers, info.id) if info else (1, 0)
        if info is not None:
            import cv2

            cv2.setNumThreads(1)  # one process per core already: its thread pool only contends
            if self.arena is not None:  # the previous pass's batches are consumed or dropped
                self.arena.reset(phys)
        # On resume, the DataLoader polls physical worker 0 first: give it the role of the
        # worker whose batch comes next in the uninterrupted round-robin order.
        epoch, step = self.epoch, self.start_step  # fixed for this pass
        logical = (phys + step) % workers
        skip = (step + workers - 1 - logical) // workers
        quota = None
        if cfg.mode == "exact" or (cfg.mode == "resampled" and cfg.epoch_batches):
            nb = self.batches_per_epoch
            quota = nb // workers + (1 if logical < nb % workers else 0)
            if quota <= skip:
                return
        reader, readers = self.rank * workers + logical, self.world_size * workers
        specs = self._specs(epoch, reader, readers, logical)
        k = 0
        while quota is None or k < quota:
            pairs, exhausted = [], False
            while len(pairs) < cfg.batch_size:
                spec = next(specs, None)
                if spec is None:
                    exhausted = True
                    break
                if k < skip:  # resuming: no decoding, but the same random stream
                    spec.skip()
                    pairs.append(None)
                    continue
                try:
                    pairs.append(spec.make())
                except SampleError as e:
                    if cfg.errors == "raise":
                        raise
                    _warn(f"skipped a pair: {e}")
            if not pairs or (exhausted and cfg.drop_last):
                return
            if k >= skip:
                yield self._collate(pairs, epoch, logical, k)
            k += 1
            if exhausted:
                return

    def _collate(self, pairs: list[dict], epoch: int, logical: int, k: int) -> dict:
        cfg = self.config
        if not cfg.transforms:
            return collate_pairs(pairs, cfg.pairs, cfg.image_dtype, self.arena)
        gen = torch.Generator().manual_seed(
            derive_seed(cfg.seed, epoch, self.rank, logical, k, "transforms"))
        # Leading realism transforms inside collation, the rest after it: the same draws from
        # the same generator in the same order as all of them as batch transforms.
        lead = PairRealism.leading(cfg.transforms)
        batch = collate_pairs(pairs, cfg.pairs, cfg.image_dtype, self.arena,
                              PairRealism(cfg.transforms[:lead], gen) if lead else None)
        for transform in cfg.transforms[lead:]:
            batch = transform(batch, gen)
        return batch


class HDF5Pairs(Dataset):
    """Map-style training pairs from one ``<split>.h5``: item k is (object, listed view) number k
    with the same pairing and output as :class:`ShardStream`; use :func:`make_loader` (it passes
    :meth:`collate`).

    Randomness (image view, resampling) is drawn from (seed, epoch, object, view), so an item is
    the same whatever worker reads it; :meth:`set_epoch` changes it.
    """

    def __init__(self, path, pairs: PairConfig = PairConfig(), seed: int = 0):
        from ..storage.hdf5 import HDF5Objects

        self.objects = HDF5Objects(path)
        check_depth(json.loads(self.objects.attrs["config"]), path, pairs)
        self.pairs = pairs
        self.seed = seed
        self._state = torch.zeros(1, dtype=torch.int64).share_memory_()  # seen by workers
        self.index = [(o, v) for o, views in enumerate(self.objects.listed_views)
                      for v in views]

    @property
    def epoch(self) -> int:
        return int(self._state[0])

    def set_epoch(self, epoch: int) -> None:
        self._state[0] = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict:
        o, p = self.index[k]
        sample = self.objects[o]
        spec, = expand(sample, self.pairs, derive_seed(self.seed, self.epoch, 0, sample.key),
                       only=p)
        return spec.make()

    def collate(self, pairs: list[dict]) -> dict:
        """Contract batch of items (pass as ``collate_fn`` to a DataLoader of your own)."""
        return collate_pairs(pairs, self.pairs)


class PairLoader:
    """A DataLoader whose workers send uint8 images and packed silhouettes (~4x less through
    shared memory) and whose batches are converted to the contract in the consuming process, on
    ``device`` if given. Iterate it like a DataLoader; ``dataset`` is the dataset given to
    :func:`make_loader`, and ``set_epoch`` reaches the (persistent) workers.
    """

    def __init__(self, loader: DataLoader, dataset, device=None):
        self.loader, self.dataset, self.device = loader, dataset, device

    @property
    def sampler(self):
        return self.loader.sampler

    def __len__(self) -> int:
        return len(self.loader)

    @property
    def start_step(self) -> int:
        """Batches of the epoch this loader skips by itself (a stream resumed with
        ``set_epoch(epoch, step)``); 0 for map-style datasets, whose consumers skip."""
        return self.dataset.start_step if isinstance(self.dataset, ShardStream) else 0

    def set_epoch(self, epoch: int, step: int = 0) -> None:
        """Set the epoch (and, for streams, the resume step) of the dataset and sampler."""
        if isinstance(self.dataset, ShardStream):
            self.dataset.set_epoch(epoch, step)
            return
        for obj in (self.dataset, self.loader.sampler):
            if hasattr(obj, "set_epoch"):
                obj.set_epoch(epoch)

    def drain_skipped(self) -> list[dict]:
        """Shards the stream skipped since the last call (:meth:`ShardStream.drain_skipped`;
        empty for map-style datasets)."""
        drain = getattr(self.dataset, "drain_skipped", None)
        return drain() if drain is not None else []

    def __iter__(self):
        non_blocking = self.device is not None and torch.device(self.device).type == "cuda"
        arena = getattr(self.loader.dataset, "arena", None)
        try:
            for batch in self.loader:
                yield to_float(batch, self.device, non_blocking, arena)
        except (ShardError, SampleError) as e:
            # A worker's error comes back with its traceback in the message: keep its own line.
            raise type(e)(worker_message(e)) from None


def worker_message(error: BaseException) -> str:
    """The original message of an exception a DataLoader worker raised (torch re-raises it in
    the main process with the worker's traceback as its message)."""
    text = str(error)
    if "Original Traceback" not in text:
        return text
    last = [line for line in text.splitlines() if line.strip()][-1]
    head, sep, rest = last.partition(": ")
    name = type(error).__name__
    return rest if sep and (head == name or head.endswith("." + name)) else last


def transport_arena(config: StreamConfig, num_workers: int, prefetch_factor: int = 2,
                    gt_points: int = 2048, allocate: bool = True) -> SlotArena:
    """Slots for the uint8 batches of ``num_workers`` workers: each worker can have
    ``prefetch_factor`` batches queued, one being read and one being written. Sized for
    ``config``'s batches with GTs of ``gt_points`` (when ``gt_points`` is not set) and
    224 px images (when ``image_size`` is 0); larger batches take the slower path. With
    ``allocate=False`` nothing is allocated yet (see :meth:`SlotArena.allocate`)."""
    p = config.pairs
    size = p.image_size or 224
    fields = transport_fields(config.batch_size, p.points, p.gt_points or gt_points, size, size,
                              stored_points=p.stored_partial_points)
    return SlotArena(num_workers, prefetch_factor + 2, layout_bytes(fields), allocate=allocate)


def shared_memory_free(path: str = "/dev/shm") -> int | None:
    """Bytes free in the shared memory filesystem (None where there is none, e.g. not Linux)."""
    try:
        st = os.statvfs(path)
    except (OSError, AttributeError):
        return None
    return st.f_bavail * st.f_frsize


# The slot arenas this process has made and still holds (train and validation loaders alike):
# the shared memory budget counts them all.
_ARENAS: weakref.WeakSet = weakref.WeakSet()


def local_processes() -> int:
    """Processes of this job on this node (torchrun's LOCAL_WORLD_SIZE; 1 without it)."""
    return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))


def shared_memory_budget(new_bytes: int) -> tuple[int, int]:
    """(bytes this node needs, bytes this process's share of it) once a new arena of
    ``new_bytes`` is added: every arena this process holds plus the new one, times the local
    processes, which all make the same loaders.

    The slots' pages are taken as workers first write them, so each process comparing only its
    own arena with the free space at the same moment passes on every rank, and together they
    overfill /dev/shm later (a worker dies with SIGBUS).
    """
    gc.collect()  # loaders already dropped give their arenas back
    mine = sum(a.total_bytes for a in _ARENAS) + new_bytes
    return mine * local_processes(), mine


def make_loader(dataset, batch_size: int = 32, num_workers: int = 2, shuffle: bool = True,
                seed: int = 0, drop_last: bool = True, device=None, shared_slots: bool = True,
                **kwargs) -> PairLoader:
    """A loader of contract batches for a :class:`ShardStream` (batching is the stream's own)
    or an :class:`HDF5Pairs` (a DistributedSampler under torch.distributed, else a seeded
    shuffle).

    Workers send uint8 images and packed silhouettes unless the stream runs batch transforms
    other than image realism;
    :class:`PairLoader` converts them (on ``device`` when given, e.g. ``"cuda"``). Workers are
    persistent by default. With ``shared_slots`` (and persistent workers), a stream's workers
    write their batches into shared memory slots made here (:func:`transport_arena`:
    (prefetch_factor + 2) x num_workers batches, ~6.6 MB each at batch 32 with 224 px images),
    when /dev/shm holds those of every loader of this process times the processes on this node
    (:func:`shared_memory_budget`); else, or with False: torch's per-tensor shared memory
    (slower, allocated as batches go). ``batch_size``,
    ``shuffle``, ``seed``, ``drop_last`` apply to HDF5Pairs only; ``kwargs`` go to DataLoader
    (e.g. ``pin_memory``, ``prefetch_factor``).
    """
    kwargs.setdefault("persistent_workers", num_workers > 0)  # no fork and warm-up per epoch
    if isinstance(dataset, ShardStream):
        if dataset.config.transforms and not PairRealism.handles(dataset.config.transforms):
            stream = dataset
        else:
            stream = dataset.with_config(image_dtype="uint8")
            if shared_slots and kwargs["persistent_workers"]:  # vipcdata.streaming.transport: why
                arena = transport_arena(stream.config, num_workers, kwargs.get("prefetch_factor") or 2,
                                        allocate=False)
                free = shared_memory_free()
                need, _ = shared_memory_budget(arena.total_bytes)
                if free is not None and need > free:
                    # Writing past a full /dev/shm kills a worker with SIGBUS: fall back before
                    # any worker starts (Docker gives 64 MB by default; --shm-size raises it).
                    ranks = local_processes()
                    whose = f" of the {ranks} processes on this node" if ranks > 1 else ""
                    _warn(f"/dev/shm has {free / 2**20:.0f} MB free, the batch slots{whose} need "
                          f"{need / 2**20:.0f} MB: using per-tensor shared memory "
                          "instead (slower; raise /dev/shm, e.g. docker run --shm-size=1g)")
                else:
                    stream.arena = arena.allocate()
                    _ARENAS.add(stream.arena)
        return PairLoader(DataLoader(stream, batch_size=None, num_workers=num_workers,
                                     **kwargs), dataset, device)
    rank, world = dist_info()
    if world > 1:
        sampler = torch.utils.data.DistributedSampler(dataset, world, rank, shuffle=shuffle,
                                                      seed=seed, drop_last=drop_last)
    elif shuffle:
        sampler = torch.utils.data.RandomSampler(dataset,
                                                 generator=torch.Generator().manual_seed(seed))
    else:
        sampler = None
    collate = functools.partial(collate_pairs, cfg=dataset.pairs, image_dtype="uint8")
    return PairLoader(DataLoader(dataset, batch_size=batch_size, sampler=sampler,
                                 num_workers=num_workers, collate_fn=collate,
                                 drop_last=drop_last, **kwargs), dataset, device)
