"""A streaming dataset of training pairs over WebDataset shards.

:class:`ShardStream` (a torch ``IterableDataset``; use it with ``DataLoader(batch_size=None)``,
see :func:`vipcdata.streaming.loaders.make_loader`) runs, inside each DataLoader worker, small
stages in the WebDataset style::

    reader plan (rank x worker) -> read tar samples -> decode objects -> expand into pair specs
    -> shuffle buffer -> materialise pairs -> collate -> batch transforms (augmentations)

Image realism (:mod:`vipcdata.streaming.realism`) at the head of the transforms runs inside
collation instead, on each pair's uint8 image as it is composited; when it is all there is, the
batches can travel as uint8.

Reading (:func:`vipcdata.streaming.segment.read_segment`): shards are opened by
:func:`vipcdata.storage.fetch.open_shard` (local files memory-mapped, HTTP and fsspec URLs
streamed with retries), their bytes checked against the manifest's size and sha256 as they pass
(``StreamConfig.read``).

Distribution (:mod:`vipcdata.streaming.shardlist`): the manifest's shard list is permuted per
epoch (seed, epoch) and laid end to end; the S = world_size x num_workers readers each take a
contiguous 1/S of its samples, so ranks and workers see disjoint objects, whatever the number of
shards.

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
reaches persistent DataLoader workers, the default of
:func:`vipcdata.streaming.loaders.make_loader`); resume with
``set_epoch(epoch, step)``, which skips the first ``step`` batches of that epoch cheaply (no image
is decoded for them) and then yields exactly what the uninterrupted run would have.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..storage.codec import decode_sample
from ..storage.errors import SampleError, ShardError
from ..storage.manifest import read_manifest
from ..storage.read_config import ReadConfig
from .collate import collate_pairs
from .pairs import PairConfig, check_depth, derive_seed, expand
from .realism.fused import PairRealism
from .segment import read_segment
from .shardlist import ShardInfo, dist_info, reader_segments, shards_from_manifest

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
            what :func:`vipcdata.loaders.make_loader` uses between processes). ``uint8`` cannot
            be combined with ``transforms`` other than realism ones.
        read: how shards are fetched and verified
            (:class:`vipcdata.storage.read_config.ReadConfig`: size and sha256 checks,
            retries, local cache).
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


def warn(msg: str) -> None:
    """One line on stderr, as the loaders say things (a skipped shard or pair, a fallback)."""
    print(f"vipcdata.loaders: {msg}", file=sys.stderr)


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
            self.shards = shards_from_manifest(source, shard_url, self.keep, manifest,
                                               config.read)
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
        skip = self.config.errors == "warn"
        if (epoch, info.url) in self._bad:  # exact mode's further rounds: known bad, not refetched
            return
        got = 0
        try:
            for raw in read_segment(info, start, stop, self.keep, self.config.read, hold=skip):
                got += 1
                try:
                    yield decode_sample(raw, info.url)
                except SampleError as e:
                    if not skip:
                        raise
                    warn(f"skipped: {e}")
        except ShardError as e:
            if not skip:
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
        warn(f"skipped shard {error}{counts}")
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
                    warn(f"skipped a pair: {e}")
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
