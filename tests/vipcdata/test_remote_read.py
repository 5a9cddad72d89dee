"""Shards from HTTP (a real http.server on 127.0.0.1), file:// and fsspec's memory://: manifests at
URLs, exact/once modes, verification as they stream, retries, skipping, the cache, categories."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _http import Faults, ShardServer
from _shards_data import corrupt, ours_shards, ours_tree  # noqa: F401

from vipcdata.storage.fetch import ReadConfig, join_url, open_shard, read_bytes, resolve_source
from vipcdata.storage.errors import ShardError
from vipcdata.storage.manifest import read_manifest
from vipcdata.streaming.loaders import make_loader
from vipcdata.streaming.shardlist import ShardInfo
from vipcdata.streaming.stream import ShardStream, StreamConfig
from vipcdata.streaming.pairs import PairConfig

SMALL = PairConfig(points=64, image_size=32)
FAST = ReadConfig(retries=3, backoff=0.01, max_backoff=0.05, timeout=10)


def cfg(**kw):
    kw.setdefault("read", FAST)
    return StreamConfig(batch_size=3, buffer=8, pairs=SMALL, **kw)


def pair_ids(batch_list):
    return [(m, int(p), int(i)) for b in batch_list
            for m, p, i in zip(b["model"], b["view_partial"], b["view_image"])]


def run(source, config, workers=0, rank=None, world=None, epoch=0, **kw):
    stream = ShardStream(source, config, rank=rank, world_size=world, **kw)
    stream.set_epoch(epoch)
    got = list(stream) if workers == 0 else list(make_loader(stream, num_workers=workers))
    return got, stream


@pytest.fixture
def copy(ours_shards, tmp_path):
    out = tmp_path / "shards"
    shutil.copytree(ours_shards, out)
    return out


def test_join_and_resolve(tmp_path):
    assert join_url("http://h:1/a/b/train.json", "train-000000.tar") == \
        "http://h:1/a/b/train-000000.tar"
    assert join_url("s3://bucket/x/train.json", "t.tar") == "s3://bucket/x/t.tar"
    assert join_url("/d/train.json", "t.tar") == "/d/t.tar"
    assert join_url("s3://b/train.json", "https://cdn/t.tar") == "https://cdn/t.tar"
    assert resolve_source("http://h/shards/train.json", "train") == "http://h/shards/train.json"
    assert resolve_source("s3://bucket/shards/", "test") == "s3://bucket/shards/test.json"
    assert resolve_source("http://h/s/train-{000000..000002}.tar", "x") == [
        f"http://h/s/train-00000{i}.tar" for i in range(3)]
    (tmp_path / "train.json").write_text("{}")
    assert resolve_source(str(tmp_path), "train") == str(tmp_path / "train.json")
    for bad in (tmp_path / "shardz", tmp_path / "test.json", tmp_path / "x-{0..1}.tar"):
        with pytest.raises(ValueError, match="does not exist"):
            resolve_source(str(bad) if "{" not in bad.name else str(bad), "test")
    with pytest.raises(ValueError, match=f"{tmp_path / 'test.json'} does not exist"):
        resolve_source(str(tmp_path), "test")


@pytest.mark.parametrize("mode", ["exact", "once"])
def test_http_and_file_urls_give_the_local_pairs(ours_shards, mode):
    local, _ = run(ours_shards / "train.json", cfg(mode=mode))
    with ShardServer(ours_shards) as server:
        remote, stream = run(f"{server.url}/train.json", cfg(mode=mode))
        assert all(s.url.startswith(server.url + "/train-") for s in stream.shards)
        assert len(server.requests()) == 6  # each shard once
    assert pair_ids(remote) == pair_ids(local) and len(pair_ids(local)) >= 18
    as_file, _ = run(f"file://{ours_shards}/train.json", cfg(mode=mode))
    assert pair_ids(as_file) == pair_ids(local)


def test_memory_fsspec_round_trip_from_vipc_shard(ours_tree, ours_shards, tmp_path):
    """`vipc shard --out memory://...` then a stream of memory://.../train.json: the local pairs."""
    import fsspec

    from vipcdata.storage.shards import shard_tree

    from _shards_data import OURS_SHARDS

    shard_tree(ours_tree, "memory://vipc-test/shards", OURS_SHARDS, progress=False,
               log=lambda m: None, staging=tmp_path / "staging")
    fs = fsspec.filesystem("memory")
    assert fs.exists("/vipc-test/shards/train.json")
    local, _ = run(ours_shards / "train.json", cfg(mode="once"))
    remote, stream = run("memory://vipc-test/shards/train.json", cfg(mode="once"))
    assert pair_ids(remote) == pair_ids(local)
    assert stream.shards[0].url == "memory://vipc-test/shards/train-000000.tar"
    fs.rm("/vipc-test", recursive=True)


@pytest.mark.parametrize("ranges,reset", [(True, False), (True, True), (False, False)])
def test_dropped_connections_lose_and_repeat_nothing(ours_shards, ranges, reset):
    """Every shard's first two responses stop mid-body (a clean close or a TCP reset) and the
    first answer is a 503: the epoch's pairs are those of an undisturbed run, with ranged
    requests resuming where the cut was (or, with a server that ignores ranges, refetched)."""
    want, _ = run(ours_shards / "train.json", cfg(mode="once"))
    names = [r["url"] for r in read_manifest(ours_shards / "train.json")["shardlist"]]
    faults = {n: Faults(drops=2, reset=reset, errors=1) for n in names}
    with ShardServer(ours_shards, ranges=ranges, faults=faults) as server:
        got, _ = run(f"{server.url}/train.json", cfg(mode="once"))
        reqs = server.requests()
    assert pair_ids(got) == pair_ids(want)
    assert len(reqs) == 4 * 6  # 503, two cut bodies, the rest
    resumed = [r for r in reqs if r.range]
    assert len(resumed) == 2 * 6
    assert all(r.status == (206 if ranges else 200) for r in resumed)


def test_retries_are_bounded_and_one_line(ours_shards):
    faults = {"train-000003.tar": Faults(drops=100, cut=0.0)}
    with ShardServer(ours_shards, faults=faults) as server:
        t0 = time.perf_counter()
        with pytest.raises(ShardError) as err:
            run(f"{server.url}/train.json", cfg(mode="once", shuffle=False))
        assert time.perf_counter() - t0 < 5
        assert len(server.requests("train-000003.tar")) == 4  # the first and 3 retries
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{server.url}/train-000003.tar: read failed "
                                              f"after 4 attempts at byte 0")


def test_manifest_errors_name_the_url(ours_shards):
    with ShardServer(ours_shards) as server:
        with pytest.raises(ShardError, match=r"/nope\.json: unreadable manifest \(missing "
                                             r"\(HTTP 404"):
            ShardStream(f"{server.url}/nope.json", cfg())
        with pytest.raises(ShardError, match=r"/train-000000\.tar: unreadable manifest"):
            ShardStream(f"{server.url}/train-000000.tar", cfg())
    assert json.loads(read_bytes(str(ours_shards / "train.json")))["schema"] == "vipc-shards"


@pytest.mark.parametrize("where", ["local", "http"])
def test_corrupt_truncated_missing_shards_are_one_line(copy, where):
    """64 random bytes in the middle of a shard (size unchanged), a truncation, a missing
    shard: each stops the stream with one line naming the shard and what differs."""
    m = read_manifest(copy / "train.json")
    corrupt(copy / "train-000001.tar")
    data = (copy / "train-000003.tar").read_bytes()
    (copy / "train-000003.tar").write_bytes(data[:len(data) // 2])
    (copy / "train-000005.tar").unlink()
    with ShardServer(copy) as server:
        base = str(copy) if where == "local" else server.url
        messages = []
        for j in (1, 3, 5):
            rec = m["shardlist"][j]
            url = f"{base}/{rec['url']}"
            only = StreamConfig(batch_size=1, mode="once", shuffle=False, pairs=SMALL, read=FAST)
            stream = ShardStream(f"{base}/train.json", only)
            stream.shards = [s for s in stream.shards if s.url == url]
            with pytest.raises(ShardError) as err:
                list(stream)
            messages.append(str(err.value))
            assert "\n" not in messages[-1] and messages[-1].startswith(url + ": ")
    full = m["shardlist"][1]["bytes"]
    assert f"corrupt (sha256 " in messages[0] and f"size {full} bytes as listed" in messages[0]
    assert f"truncated ({len(data) // 2} bytes, the manifest says {len(data)})" in messages[1]
    assert "missing" in messages[2]
    # Unverified (ReadConfig(verify=False)), the corrupt shard streams without a word.
    plain = StreamConfig(batch_size=1, mode="once", shuffle=False, pairs=SMALL,
                         read=ReadConfig(verify=False))
    stream = ShardStream(copy / "train.json", plain)
    stream.shards = [stream.shards[1]]
    try:
        list(stream)
    except Exception as e:  # the random bytes may hit a PNG or a header: never a sha256 check
        assert "sha256" not in str(e)


def test_verification_reads_each_byte_once(copy):
    """The digest comes from the bytes the reader takes: a shard read through open_shard is
    read once (all its bytes, no more), over HTTP counted by the server."""
    rec = read_manifest(copy / "train.json")["shardlist"][2]
    with ShardServer(copy) as server:
        reader = open_shard(f"{server.url}/{rec['url']}", rec["bytes"], rec["sha256"], FAST)
        from vipcdata.storage.tar_reader import iter_tar

        assert len(list(iter_tar(reader, "x"))) == 1
        reader.finish()
        reader.close()
        assert reader.read_bytes == rec["bytes"]
        assert [r.sent for r in server.requests()] == [rec["bytes"]]


@pytest.mark.parametrize("workers", [0, 2])
def test_skip_keeps_ranks_in_lockstep_and_reports_the_loss(copy, workers):
    """errors='warn' (--on-corrupt skip): the corrupt shard gives no pair at all, every rank
    still yields the manifest's batch count, and the skip is reported with its loss."""
    m = read_manifest(copy / "train.json")
    corrupt(copy / "train-000004.tar")
    bad_model = json.loads(read_bytes(str(copy / "train.json")))["shardlist"][4]
    with ShardServer(copy) as server:
        counts, events, models = [], [], set()
        for rank in range(2):
            got, stream = run(f"{server.url}/train.json", cfg(errors="warn"), workers, rank, 2)
            counts.append(len(got))
            models |= {mm for b in got for mm in b["model"]}
            events += stream.drain_skipped()
            assert len(stream) == m["pairs"] // (2 * 3)
    assert counts == [len(stream)] * 2
    assert len(events) == 1
    ev = events[0]
    assert ev["shard"] == f"{server.url}/train-000004.tar" and "sha256" in ev["reason"]
    assert ev["pairs_lost"] == bad_model["pairs"] and ev["samples_lost"] == 1
    assert len(models) == 5  # the five good objects, none from the corrupt shard
    assert stream.drain_skipped() == []


def test_cache_second_epoch_fetches_nothing_and_evicts_lru(ours_shards, tmp_path):
    cache = tmp_path / "cache"
    read = ReadConfig(retries=1, backoff=0.01, cache_dir=str(cache))
    with ShardServer(ours_shards) as server:
        stream = ShardStream(f"{server.url}/train.json", cfg(read=read))
        first = list(make_loader(stream, num_workers=2))
        n = len(server.requests())
        assert n >= 6 and len(list(cache.glob("*.tar"))) == 6
        assert not list(cache.glob(".*.tmp"))
        stream.set_epoch(1)
        second = list(make_loader(stream, num_workers=2))
        assert len(server.requests()) == n  # no request for any shard
        plain, _ = run(f"{server.url}/train.json", cfg(), 2, epoch=1)
        assert pair_ids(second) == pair_ids(plain) and len(second) == len(first)
        # A cache smaller than the shards keeps the most recently used ones only.
        sizes = [r["bytes"] for r in read_manifest(ours_shards / "train.json")["shardlist"]]
        small = ReadConfig(retries=1, backoff=0.01, cache_dir=str(tmp_path / "small"),
                           cache_bytes=2 * max(sizes))
        run(f"{server.url}/train.json", cfg(read=small, mode="once", shuffle=False))
        kept = sorted((tmp_path / "small").glob("*.tar"))
        shas = [r["sha256"] for r in read_manifest(ours_shards / "train.json")["shardlist"]]
        assert 1 <= len(kept) <= 2 and sum(p.stat().st_size for p in kept) <= 2 * max(sizes)
        assert {p.stem for p in kept} <= set(shas[-2:])  # the last read ones


def test_categories_fetch_only_their_shards(ours_shards):
    m = read_manifest(ours_shards / "train.json")
    holding = {r["url"] for r in m["shardlist"] if "03001627" in r["categories"]}  # chair
    assert 0 < len(holding) < len(m["shardlist"])
    with ShardServer(ours_shards) as server:
        got, _ = run(f"{server.url}/train.json", cfg(mode="once", categories=("chair",)))
        fetched = {r.path.lstrip("/") for r in server.requests()}
    assert fetched == holding
    assert len(pair_ids(got)) == m["categories"]["03001627"]["pairs"]


def torchrun_over_http(root: Path, out: Path, *extra):
    out.mkdir()
    with ShardServer(root) as server:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
               "--master_port", str(29700 + os.getpid() % 1000),
               str(Path(__file__).parent / "_shards_ddp.py"), f"{server.url}/train.json",
               str(out), *extra]
        res = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"),
                             capture_output=True, text=True, timeout=240)
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        reqs = server.requests()
    return [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)], reqs, server


def test_ddp_two_ranks_stream_exact_mode_over_http(ours_shards, tmp_path):
    """torchrun, gloo, 2 ranks x 2 workers, the manifest and shards over HTTP: equal batch
    counts (an all_reduce per batch would hang otherwise), disjoint objects, and each shard
    requested by the readers whose range holds it only."""
    ranks, reqs, _ = torchrun_over_http(ours_shards, tmp_path / "ddp")
    for e in range(2):
        n = [len(r["epochs"][e]) for r in ranks]
        assert n[0] == n[1] == ranks[0]["len"] == 4
        models = [{mm for b in r["epochs"][e] for mm, _ in b} for r in ranks]
        assert not models[0] & models[1]
    # Each shard is requested by the reader whose range holds it, once per pass over that range
    # (a reader whose range holds fewer pairs than its quota of 2 batches x 3 goes over it
    # twice); no reader requests another's shards.
    from collections import Counter

    from vipcdata.streaming.shardlist import reader_segments
    from vipcdata.streaming.pairs import derive_seed

    m = read_manifest(ours_shards / "train.json")
    infos = [ShardInfo(r["url"], r["nsamples"], r["pairs"]) for r in m["shardlist"]]
    want = Counter()
    for epoch in range(2):
        order = np.random.default_rng(derive_seed(0, epoch, "shards")).permutation(len(infos))
        for reader in range(4):
            segs = reader_segments(infos, order, reader, 4)
            held = sum(infos[j].pairs for j, _, _ in segs)
            for j, _, _ in segs:
                want["/" + infos[j].url] += -(-6 // held)
    assert Counter(r.path for r in reqs) == want


def test_ddp_skip_keeps_ranks_in_lockstep_over_http(copy, tmp_path):
    """The same with a corrupt shard and errors='warn': every rank still runs the manifest's
    batch count (all_reduce per batch), the shard's object never appears, each epoch reports
    the skip once."""
    corrupt(copy / "train-000003.tar")
    bad = read_manifest(copy / "train.json")["shardlist"][3]
    ranks, _, server = torchrun_over_http(copy, tmp_path / "ddp", "warn")
    seen = set()
    for e in range(2):
        n = [len(r["epochs"][e]) for r in ranks]
        assert n[0] == n[1] == ranks[0]["len"] == 4
        seen |= {mm for r in ranks for b in r["epochs"][e] for mm, _ in b}
        events = [ev for r in ranks for ev in r["skipped"][e]]
        assert [ev["shard"] for ev in events] == [f"{server.url}/train-000003.tar"]
        assert events[0]["pairs_lost"] == bad["pairs"] and events[0]["epoch"] == e
    assert len(seen) == 5


def test_a_local_shard_changed_after_its_verified_read_is_checked_again(copy, monkeypatch):
    """Local files are hashed once per machine and file version: rewritten in place (same
    size) after a verified epoch, the shard is caught on the next read."""
    from vipcdata.storage import verified

    monkeypatch.setattr(verified, "RACY_SECONDS", 0.0)  # the copy's versions are recorded
    config = cfg(mode="once", shuffle=False)
    assert len(pair_ids(run(copy / "train.json", config)[0])) == 24
    time.sleep(0.01)  # past the filesystem's timestamp granularity
    corrupt(copy / "train-000002.tar")
    with pytest.raises(ShardError, match=r"train-000002\.tar: corrupt \(sha256"):
        run(copy / "train.json", config)


def test_large_members_across_blocks_read_and_verify_alike(tmp_path):
    """Members larger than the 1 MiB hashing/fetch block and members straddling blocks: the
    same payloads and a passing check from a mapped file, HTTP and memory://; one changed
    byte past the first block is caught on each."""
    import fsspec

    from vipcdata.storage.tar_reader import iter_tar
    from vipcdata.storage.tar_writer import TarShard

    rng = np.random.default_rng(1)
    sizes = [3 * (1 << 20) + 100, 700_000, 10, 1 << 20, 500_001]
    fields = [(f"f{i}.bin", rng.bytes(n)) for i, n in enumerate(sizes)]
    (tmp_path / "s").mkdir()
    shard = TarShard(tmp_path / "s" / "big-000000.tar")
    shard.add("obj", fields, "02691156", 1)
    rec = shard.close()
    path = tmp_path / "s" / rec["url"]
    fs = fsspec.filesystem("memory")
    fs.pipe("/vipc-big/big-000000.tar", path.read_bytes())

    def read_all(url):
        reader = open_shard(url, rec["bytes"], rec["sha256"], FAST)
        try:
            got = list(iter_tar(reader, url))
            reader.finish()
        finally:
            reader.close()
        return {k: bytes(v) for k, v in got[0].items() if k != "__key__"}

    from vipcdata.storage import verified

    verified.forget_all()
    with ShardServer(tmp_path / "s") as server:
        urls = [str(path), f"{server.url}/{rec['url']}", "memory://vipc-big/big-000000.tar"]
        for url in urls:
            got = read_all(url)
            assert [got[n] for n, _ in fields] == [d for _, d in fields]
        data = bytearray(path.read_bytes())
        data[(1 << 20) + 5000] ^= 1
        time.sleep(0.01)
        path.write_bytes(bytes(data))
        fs.pipe("/vipc-big/big-000000.tar", bytes(data))
        for url in urls:
            with pytest.raises(ShardError, match="corrupt"):
                read_all(url)
    fs.rm("/vipc-big", recursive=True)


def test_background_hash_is_sha256_of_the_blocks_in_order():
    """The reader's threaded hash against hashlib over the same blocks (bytes and views, of
    every size around hashlib's 2 KiB GIL threshold), more blocks than may wait at once; a hash
    given up ends its thread."""
    import hashlib

    from vipcdata.storage.fetch import BackgroundHash

    rng = np.random.default_rng(3)
    data = rng.bytes(5 << 20)
    cuts = np.sort(rng.choice(len(data), 300, replace=False))
    blocks = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)])]
    bg = BackgroundHash(pending=2)
    for i, block in enumerate(blocks):
        bg.update(memoryview(block) if i % 2 else block)
    assert bg.hexdigest() == hashlib.sha256(data).hexdigest()
    assert bg.hexdigest() == hashlib.sha256(data).hexdigest()  # asked twice: the same
    dropped = BackgroundHash()
    dropped.update(data[:4096])
    dropped.close()
    dropped._thread.join(timeout=10)
    assert not dropped._thread.is_alive()
