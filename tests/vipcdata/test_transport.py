"""vipcdata.streaming.transport: batches through preallocated shared memory slots, and every fallback."""

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import ours_shards, ours_tree  # noqa: F401

from vipcdata.streaming.contract import to_float
from vipcdata.streaming.loaders import make_loader, transport_arena
from vipcdata.streaming.pairs import PairConfig
from vipcdata.streaming.stream import ShardStream, StreamConfig
from vipcdata.streaming.transport import ALIGN, SlotArena, layout_bytes

PAIRS = PairConfig(points=128)


def fields(b=2):
    return {"x": ((b, 5, 3), np.float32), "img": ((b, 3, 7, 7), np.uint8)}


def test_slots_round_trip_alignment_and_exhaustion():
    arena = SlotArena(workers=2, slots=2, slot_bytes=layout_bytes(fields()))
    got = arena.write(1, fields())
    assert got is not None
    ref, arrays = got
    arrays["x"][...] = np.arange(30, dtype=np.float32).reshape(2, 5, 3)
    arrays["img"][...] = 7
    offsets = [off for _, off, _, _ in ref.fields]
    assert offsets[0] == 0 and all(o % ALIGN == 0 for o in offsets)
    # Another process would see the same bytes: read back through the descriptor alone.
    back = arena.arrays(ref)
    assert np.array_equal(back["x"], np.arange(30, dtype=np.float32).reshape(2, 5, 3))
    assert back["img"].dtype == np.uint8 and (back["img"] == 7).all()
    assert arena.busy_slots(1) == 1 and arena.busy_slots(0) == 0
    second = arena.write(1, fields())
    assert second is not None and second[0].slot != ref.slot
    assert arena.write(1, fields()) is None  # both slots of worker 1 are busy
    arena.release(ref)
    assert arena.write(1, fields())[0].slot == ref.slot
    arena.reset(1)
    assert arena.busy_slots(1) == 0
    assert arena.write(0, fields(b=3)) is None  # larger than a slot
    assert arena.write(5, fields()) is None  # no such worker
    arena.reset(5)  # nothing to free, no error


def assert_same(got, want):
    assert len(got) == len(want) and want
    for g, w in zip(got, want):
        assert list(g) == list(w)
        for k in w:
            assert torch.equal(g[k], w[k]) if isinstance(w[k], torch.Tensor) else g[k] == w[k]


def test_loader_batches_travel_in_slots_and_equal_the_in_process_ones(ours_shards):  # noqa: F811
    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=5, pairs=PAIRS),
                         rank=0, world_size=1)
    loader = make_loader(stream, num_workers=1)
    arena = loader.loader.dataset.arena
    assert isinstance(arena, SlotArena)
    # What the worker sends: a slot descriptor and the small entries, no tensors.
    raw = list(loader.loader)
    assert raw and all(set(b) == {"_slot", "_small"} for b in raw)
    got = [to_float(b, arena=arena) for b in raw]
    assert arena.busy_slots(0) == 0  # every slot given back
    assert_same(got, list(stream))  # one worker: the in-process split, no transport at all
    with pytest.raises(ValueError, match="pass the arena"):
        to_float(raw[0])


def test_abandoned_epochs_and_too_few_or_too_small_slots(ours_shards):  # noqa: F811
    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=3, pairs=PAIRS),
                         rank=0, world_size=1)
    plain = make_loader(stream, num_workers=2, persistent_workers=False)  # no arena
    stream.set_epoch(2)
    want = list(plain)
    loader = make_loader(stream, num_workers=2)
    for e in range(3):  # break off each epoch early: dropped batches must not keep slots
        loader.set_epoch(e)
        list(itertools.islice(loader, 2))
    loader.set_epoch(2)
    assert_same(list(loader), want)
    arena = loader.loader.dataset.arena
    assert [arena.busy_slots(w) for w in range(2)] == [0, 0]  # none lost to dropped batches
    # One slot per worker (batches often take the per-tensor fallback), and slots too small
    # for any batch (all of them do).
    for slot_bytes in (loader.loader.dataset.arena.slot_bytes, 64):
        other = make_loader(stream, num_workers=2)
        other.loader.dataset.arena = SlotArena(2, 1, slot_bytes)
        other.set_epoch(2)
        assert_same(list(other), want)


def test_arena_sizing_follows_the_config():
    cfg = StreamConfig(batch_size=4, pairs=PairConfig(points=100, image_size=32))
    arena = transport_arena(cfg, num_workers=3, prefetch_factor=2)
    assert (arena.workers, arena.slots) == (3, 4)
    need = 4 * 100 * 3 * 4 + 4 * 2048 * 3 * 4 + 4 * 3 * 32 * 32 + 4 * 32 * 4
    assert need <= arena.slot_bytes < need + 4 * ALIGN


def test_non_persistent_workers_get_no_arena(ours_shards):  # noqa: F811
    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=5, pairs=PAIRS),
                         rank=0, world_size=1)
    loader = make_loader(stream, num_workers=1, persistent_workers=False)
    assert loader.loader.dataset.arena is None
    assert len(list(loader)) == len(list(stream))
    assert make_loader(stream, num_workers=1, shared_slots=False).loader.dataset.arena is None


def test_too_small_dev_shm_is_detected_before_the_workers_start(ours_shards, monkeypatch, capsys):  # noqa: F811
    """Less free shared memory than the slots need (Docker's 64 MB default at paper batch sizes):
    one warning naming both sizes, no arena, and the same batches through per-tensor memory."""
    import vipcdata.streaming.loaders as loaders

    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=3, pairs=PAIRS),
                         rank=0, world_size=1)
    want = list(make_loader(stream, num_workers=2))
    need = transport_arena(stream.config, 2, allocate=False).total_bytes
    monkeypatch.setattr(loaders, "shared_memory_free", lambda path="/dev/shm": need - 1)
    capsys.readouterr()
    loader = make_loader(stream, num_workers=2)
    err = capsys.readouterr().err
    assert err.count("vipcdata.loaders:") == 1 and f"need {need / 2**20:.0f} MB" in err and "per-tensor" in err
    assert loader.loader.dataset.arena is None
    assert_same(list(loader), want)
    monkeypatch.setattr(loaders, "shared_memory_free", lambda path="/dev/shm": need)
    assert make_loader(stream, num_workers=2).loader.dataset.arena is not None


def test_dev_shm_budget_counts_every_loader_and_every_local_rank(ours_shards, monkeypatch, capsys):  # noqa: F811
    """A simulated /dev/shm with room for three arenas: one process gets both its train and
    validation arenas; with two processes on the node (LOCAL_WORLD_SIZE=2, as torchrun sets it)
    the first loader's two arenas fit, the second loader's would make four and falls back."""
    import vipcdata.streaming.loaders as loaders

    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=3, pairs=PAIRS),
                         rank=0, world_size=1)
    one = transport_arena(stream.config, 1, allocate=False).total_bytes
    monkeypatch.setattr(loaders, "shared_memory_free", lambda path="/dev/shm": 3 * one)
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
    train, val = make_loader(stream, num_workers=1), make_loader(stream, num_workers=1)
    assert train.loader.dataset.arena is not None and val.loader.dataset.arena is not None
    del train, val
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    capsys.readouterr()
    train, val = make_loader(stream, num_workers=1), make_loader(stream, num_workers=1)
    assert train.loader.dataset.arena is not None
    assert val.loader.dataset.arena is None
    err = capsys.readouterr().err
    assert "of the 2 processes on this node need" in err and f"need {4 * one / 2**20:.0f} MB" in err
    assert len(list(val)) == len(list(stream))  # the fallback still delivers
