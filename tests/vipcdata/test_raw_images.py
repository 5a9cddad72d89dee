"""``vipc shard --image-format raw``: exact round trip, identical batches to PNG shards."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import RELEASE_SPLIT, ours_shards, ours_tree, release_shards, release_tree, shard  # noqa: F401
from test_shards import all_shard_samples, check_against_tree, tar_samples

from vipcdata.cli import main as vipc
from vipcdata.storage import codec
from vipcdata.storage.fetch import MappedTar
from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.shards import ShardConfig
from vipcdata.storage.tar_reader import iter_tar
from vipcdata.streaming.loaders import make_loader
from vipcdata.streaming.stream import ShardStream, StreamConfig
from vipcdata.streaming.pairs import PairConfig

RAW = ShardConfig(maxcount=1, image_size=0, image_format="raw")


@pytest.fixture(scope="module")
def raw_ours(ours_tree, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("raw_ours")
    shard(ours_tree, out, RAW)
    return out


@pytest.fixture(scope="module")
def raw_release(release_tree, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("raw_release")
    shard(release_tree, out, ShardConfig(maxcount=2, image_format="raw", split=RELEASE_SPLIT))
    return out


def test_raw_round_trip_is_exact(ours_tree, ours_shards, raw_ours):  # noqa: F811
    for split in ("train", "test"):
        raw, png = all_shard_samples(raw_ours, split), all_shard_samples(ours_shards, split)
        assert [s.key for s in raw] == [s.key for s in png]
        for r, p in zip(raw, png):
            assert r.raw and not p.raw and r.meta["schema_version"] == 3
            check_against_tree(r, ours_tree)
            for v in range(r.views):
                assert np.array_equal(r.image(v), p.image(v))
                bgra = p.image(v)  # raw stores RGB(A) planes: channel c of plane order
                assert r.planes(v).shape == (bgra.shape[2],) + bgra.shape[:2]
                assert np.array_equal(r.planes(v)[0], bgra[..., 2])  # red
                assert np.array_equal(r.planes(v), p.planes(v))
                assert np.array_equal(r.silhouette(v), p.silhouette(v))
                assert np.array_equal(np.unpackbits(r.silhouette_bits(v), axis=-1,
                                                    count=r.image(v).shape[1]),
                                      p.silhouette(v) // 255)
    m = read_manifest(raw_ours / "train.json")
    assert m["sample_schema_version"] == 3 and m["config"]["image_format"] == "raw"
    png = read_manifest(ours_shards / "train.json")
    assert png["sample_schema_version"] == png["config"]["sample_schema_version"] == 4


def test_mapped_tar_reads_the_same_samples(raw_ours, ours_shards):  # noqa: F811
    for root in (raw_ours, ours_shards):
        path = root / "train-000000.tar"
        plain = list(iter_tar(open(path, "rb"), str(path)))
        mapped = list(iter_tar(MappedTar(path, zero_copy=4096), str(path)))
        assert [sorted(s) for s in plain] == [sorted(s) for s in mapped]
        for a, b in zip(plain, mapped):
            assert a["__key__"] == b["__key__"]
            assert all(bytes(a[k]) == bytes(b[k]) for k in a if k != "__key__")
            assert any(isinstance(b[k], memoryview) for k in b)  # payloads >= 4 KiB


def batches(root, pairs, workers=None, epochs=(0, 1), **kw):
    stream = ShardStream(root / "train.json", StreamConfig(batch_size=5, pairs=pairs, **kw),
                         rank=0, world_size=1)
    loader = make_loader(stream, num_workers=workers) if workers is not None else stream
    out = []
    for e in epochs:
        loader.set_epoch(e)
        out += list(loader)
    return out


def assert_same(a, b):
    assert len(a) == len(b) and a
    for x, y in zip(a, b):
        assert list(x) == list(y)  # same keys in the same order
        for k in x:
            if isinstance(x[k], torch.Tensor):
                assert x[k].dtype == y[k].dtype and torch.equal(x[k], y[k]), k
            else:
                assert x[k] == y[k], k


@pytest.mark.parametrize("pairs", [PairConfig(points=128), PairConfig.reference(points=300),
                                   PairConfig(points=128, background="white", image_size=48)])
def test_raw_and_png_give_identical_batches(ours_shards, raw_ours, pairs):  # noqa: F811
    assert_same(batches(ours_shards, pairs), batches(raw_ours, pairs))
    uint8 = dict(image_dtype="uint8")
    assert_same(batches(ours_shards, pairs, **uint8), batches(raw_ours, pairs, **uint8))


def test_raw_and_png_identical_through_workers_and_release(ours_shards, raw_ours,  # noqa: F811
                                                           release_shards, raw_release):
    pairs = PairConfig(points=128)
    assert_same(batches(ours_shards, pairs, workers=2), batches(raw_ours, pairs, workers=2))
    assert_same(batches(ours_shards, pairs), batches(raw_ours, pairs, workers=0))
    # Worker transport (shared memory, small entries by value) == the in-process contract.
    assert_same(batches(raw_ours, pairs, workers=1), batches(raw_ours, pairs))
    for p in (pairs, PairConfig.reference(points=300), PairConfig(points=128, image_size=112)):
        assert_same(batches(release_shards, p), batches(raw_release, p))
    resumed = ShardStream(raw_ours / "train.json", StreamConfig(batch_size=5, pairs=pairs),
                          rank=0, world_size=1)
    resumed.set_epoch(1, 2)
    assert_same(list(resumed), batches(ours_shards, pairs, epochs=(1,))[2:])


def test_raw_option_checks_and_cli(ours_tree, tmp_path):  # noqa: F811
    with pytest.raises(ValueError, match="WebDataset shards only"):
        ShardConfig(formats=("webdataset", "hdf5"), image_format="raw")
    with pytest.raises(ValueError, match="image_format"):
        ShardConfig(image_format="jpeg")
    out = tmp_path / "raw"
    res = CliRunner().invoke(vipc, ["shard", "--src", str(ours_tree), "--out", str(out),
                                    "--image-format", "raw", "--image-size", "0",
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    samples = tar_samples(out / "train-000000.tar")
    assert samples and all(s.raw for s in samples)
    res = CliRunner().invoke(vipc, ["shard", "--src", str(ours_tree), "--out", str(out),
                                    "--format", "both", "--image-format", "raw"])
    assert res.exit_code != 0 and "WebDataset shards only" in res.output
    res = CliRunner().invoke(vipc, ["inspect", str(out), "--samples", "0"])
    assert res.exit_code == 0 and "(4, 64, 64) x 4 (uint8 RGBA planes)" in res.output, res.output
    assert "(64, 8) x 4 (uint8 packed bits)" in res.output


def test_unknown_schema_and_bad_raw_payloads_are_refused(raw_ours):
    path = raw_ours / "train-000000.tar"
    raw = next(iter_tar(open(path, "rb"), str(path)))
    meta = json.loads(raw["meta.json"])
    with pytest.raises(codec.SampleError, match="schema_version 6 is not one of"):
        codec.decode_sample({**raw, "meta.json": json.dumps({**meta, "schema_version": 6})
                             .encode()})
    # A known version whose layout is another: raw images under the standard layout's 5.
    with pytest.raises(codec.SampleError, match="schema_version 5 with the images of schema 3"):
        codec.decode_sample({**raw, "meta.json": json.dumps({**meta, "schema_version": 5})
                             .encode()})
    # Schema 2 (interleaved BGR(A) raw images) is refused with what to do about it.
    with pytest.raises(codec.SampleError, match="schema_version 2 .*re-run `vipc shard"):
        codec.decode_sample({**raw, "meta.json": json.dumps({**meta, "schema_version": 2})
                             .encode()})
    with pytest.raises(codec.SampleError, match="images.npy"):
        codec.decode_sample({**raw, "images.npy": codec.npy_bytes(np.zeros((1, 2, 2, 3),
                                                                           np.uint8))})
    broken = dict(raw)
    del broken["silhouettes.npy"]
    with pytest.raises(codec.SampleError, match="missing field 'silhouettes.npy'"):
        codec.decode_sample(broken)


def test_raw_shards_of_the_retired_layout_are_not_resumed(ours_tree, raw_ours, tmp_path):  # noqa: F811
    import shutil

    old = tmp_path / "old"
    shutil.copytree(raw_ours, old)
    for name in ("train.json", "test.json"):  # as schema 2 wrote them: no layout in the config
        m = json.loads((old / name).read_text())
        del m["config"]["sample_schema_version"]
        m["sample_schema_version"] = 2
        (old / name).write_text(json.dumps(m))
    with pytest.raises(ValueError, match="other options.*sample_schema_version"):
        shard(ours_tree, old, RAW)
