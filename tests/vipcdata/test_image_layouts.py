"""The stored image layouts other than the planar default: ``vipc shard --image-format raw`` (uint8
arrays) and ``--image-layout standard`` (plain per-view PNGs that viewers and webdataset's own
decoders read as the image). Each round-trips exactly and gives the samples and batches of the
planar shards; then what is particular to each."""

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import webdataset
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import (layout_config, layout_shards, ours_shards, ours_tree,  # noqa: F401
                          release_shards, release_tree, shard)
from test_shards import all_shard_samples, check_against_tree, tar_samples

from vipcdata.cli import main as vipc
from vipcdata.loaders import HDF5Pairs, ShardStream, StreamConfig, make_loader
from vipcdata.storage import codec
from vipcdata.storage.fetch import MappedTar
from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.shards import ShardConfig
from vipcdata.storage.tar_reader import iter_tar
from vipcdata.streaming.pairs import PairConfig

# Each layout but planar: the meta.json / manifest-config entry that names it, its sample schema
# (planar's is 4), its `vipc shard` option and how `vipc inspect` describes its 64 px RGBA views.
LAYOUTS = {
    "raw": dict(entry=("image_format", "raw"), schema=3, flags=["--image-format", "raw"],
                inspect=["(4, 64, 64) x 4 (uint8 RGBA planes)", "(64, 8) x 4 (uint8 packed bits)"]),
    "standard": dict(entry=("image_layout", "standard"), schema=5,
                     flags=["--image-layout", "standard"],
                     inspect=["(64, 64, 4) x 4 (uint8 RGBA, plain PNGs: the standard layout)"]),
}
PAIRS = [PairConfig(points=128), PairConfig.reference(points=300),
         PairConfig(points=128, background="white", image_size=48)]


def batches(root, pairs, workers=None, epochs=(0, 1), **kw):
    """The batches of ``root``'s train split over ``epochs``, in-process or through a loader."""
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


@pytest.mark.parametrize("layout", LAYOUTS)
def test_layout_round_trip_is_exact(layout, layout_shards, ours_tree, ours_shards):  # noqa: F811
    root = layout_shards(layout)
    (entry, value), schema = LAYOUTS[layout]["entry"], LAYOUTS[layout]["schema"]
    for split in ("train", "test"):
        got, planar = all_shard_samples(root, split), all_shard_samples(ours_shards, split)
        assert [s.key for s in got] == [s.key for s in planar]
        for s, p in zip(got, planar):
            assert (s.raw, s.standard) == (layout == "raw", layout == "standard")
            assert not p.raw and not p.standard
            assert s.meta["schema_version"] == schema and s.meta[entry] == value
            assert "image_boxes" not in s.meta  # planar's crop boxes
            check_against_tree(s, ours_tree)
            for v in range(s.views):
                bgra = p.image(v)
                assert np.array_equal(s.image(v), bgra)
                # Planes are RGB(A): channel c of plane order.
                assert s.planes(v).shape == (bgra.shape[2],) + bgra.shape[:2]
                assert np.array_equal(s.planes(v)[0], bgra[..., 2])  # red
                assert np.array_equal(s.planes(v), p.planes(v))
                assert np.array_equal(s.silhouette(v), p.silhouette(v))
                assert np.array_equal(s.silhouette_bits(v), p.silhouette_bits(v))
                assert np.array_equal(np.unpackbits(s.silhouette_bits(v), axis=-1,
                                                    count=bgra.shape[1]), p.silhouette(v) // 255)
    m = read_manifest(root / "train.json")
    assert m["sample_schema_version"] == m["config"]["sample_schema_version"] == schema
    assert m["config"][entry] == value
    planar = read_manifest(ours_shards / "train.json")
    assert planar["sample_schema_version"] == planar["config"]["sample_schema_version"] == 4
    assert "image_layout" not in planar["config"]


@pytest.mark.parametrize("pairs", PAIRS)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_layout_gives_the_batches_of_planar(layout, layout_shards, ours_shards, pairs):  # noqa: F811
    root = layout_shards(layout)
    assert_same(batches(ours_shards, pairs), batches(root, pairs))
    uint8 = dict(image_dtype="uint8")
    assert_same(batches(ours_shards, pairs, **uint8), batches(root, pairs, **uint8))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_layout_same_through_workers_resumed_and_on_release(layout, layout_shards,  # noqa: F811
                                                            ours_shards, release_shards):
    root, release = layout_shards(layout), layout_shards(layout, "release")
    pairs = PairConfig(points=128)
    assert_same(batches(ours_shards, pairs, workers=2), batches(root, pairs, workers=2))
    assert_same(batches(ours_shards, pairs), batches(root, pairs, workers=0))
    # Worker transport (shared memory, small entries by value) == the in-process contract.
    assert_same(batches(root, pairs, workers=1), batches(root, pairs))
    # The release: no silhouettes, 137 px resized.
    for p in (pairs, PairConfig.reference(points=300), PairConfig(points=128, image_size=112)):
        assert_same(batches(release_shards, p), batches(release, p))
    resumed = ShardStream(root / "train.json", StreamConfig(batch_size=5, pairs=pairs),
                          rank=0, world_size=1)
    resumed.set_epoch(1, 2)
    assert_same(list(resumed), batches(ours_shards, pairs, epochs=(1,))[2:])


@pytest.mark.parametrize("layout", LAYOUTS)
def test_cli_writes_the_layout_the_api_writes(layout, layout_shards, ours_tree, tmp_path):  # noqa: F811
    out = tmp_path / layout
    args = ["shard", "--src", str(ours_tree), "--out", str(out), "--image-size", "0",
            "--maxcount", "1", "--no-progress"]
    res = CliRunner().invoke(vipc, args + LAYOUTS[layout]["flags"])
    assert res.exit_code == 0, res.output
    samples = tar_samples(out / "train-000000.tar")
    assert samples and all(getattr(s, layout) for s in samples)
    assert (out / "train-000000.tar").read_bytes() == \
        (layout_shards(layout) / "train-000000.tar").read_bytes()
    res = CliRunner().invoke(vipc, args)  # a planar rerun into these shards is refused
    entry = LAYOUTS[layout]["entry"][0]
    assert res.exit_code != 0 and "other options" in res.output and entry in res.output, \
        res.output
    res = CliRunner().invoke(vipc, ["inspect", str(out), "--samples", "0"])
    assert res.exit_code == 0, res.output
    for line in LAYOUTS[layout]["inspect"]:
        assert line in res.output, res.output


@pytest.mark.parametrize("options, says", [
    pytest.param(dict(image_layout="tiled"), "image_layout", id="unknown-layout"),
    pytest.param(dict(image_format="jpeg"), "image_format", id="unknown-format"),
    pytest.param(dict(image_layout="standard", image_format="raw"), "for PNG images",
                 id="standard-raw"),
    pytest.param(dict(formats=("webdataset", "hdf5"), image_format="raw"),
                 "WebDataset shards only", id="raw-hdf5"),
])
def test_shard_config_refuses_bad_layouts(options, says):
    with pytest.raises(ValueError, match=says):
        ShardConfig(**options)


@pytest.mark.parametrize("flags, says", [
    pytest.param(["--image-layout", "standard", "--image-format", "raw"], "for PNG images",
                 id="standard-raw"),
    pytest.param(["--format", "both", "--image-format", "raw"], "WebDataset shards only",
                 id="raw-hdf5"),
])
def test_cli_refuses_bad_layouts(flags, says, ours_tree, tmp_path):  # noqa: F811
    res = CliRunner().invoke(vipc, ["shard", "--src", str(ours_tree), "--out",
                                    str(tmp_path / "bad"), *flags])
    assert res.exit_code != 0 and says in res.output, res.output


def test_shard_help_gives_the_output_and_points_to_format_md():
    res = CliRunner().invoke(vipc, ["shard", "--help"])
    assert res.exit_code == 0 and "Layout: <split>-NNNNNN.tar" in res.output \
        and "docs/FORMAT.md" in res.output


def test_mapped_tar_reads_the_same_samples(layout_shards):  # noqa: F811
    for layout in ("planar", *LAYOUTS):
        path = layout_shards(layout) / "train-000000.tar"
        plain = list(iter_tar(open(path, "rb"), str(path)))
        mapped = list(iter_tar(MappedTar(path, zero_copy=4096), str(path)))
        assert [sorted(s) for s in plain] == [sorted(s) for s in mapped]
        for a, b in zip(plain, mapped):
            assert a["__key__"] == b["__key__"]
            assert all(bytes(a[k]) == bytes(b[k]) for k in a if k != "__key__")
            assert any(isinstance(b[k], memoryview) for k in b)  # payloads >= 4 KiB


# Raw images.

def test_unknown_schema_and_bad_raw_payloads_are_refused(layout_shards):  # noqa: F811
    path = layout_shards("raw") / "train-000000.tar"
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


def test_raw_shards_of_the_retired_layout_are_not_resumed(ours_tree, layout_shards, tmp_path):  # noqa: F811
    old = tmp_path / "old"
    shutil.copytree(layout_shards("raw"), old)
    for name in ("train.json", "test.json"):  # as schema 2 wrote them: no layout in the config
        m = json.loads((old / name).read_text())
        del m["config"]["sample_schema_version"]
        m["sample_schema_version"] = 2
        (old / name).write_text(json.dumps(m))
    with pytest.raises(ValueError, match="other options.*sample_schema_version"):
        shard(ours_tree, old, layout_config("raw"))


# The standard layout.

def test_webdataset_default_decoders_read_standard_images(ours_tree, layout_shards):  # noqa: F811
    """The library's own "rgba8" / "l8" decoders give the view's image and silhouette: the
    tree's files, in RGB(A) order."""
    from vipcdata import layout

    root = layout_shards("standard")
    urls = sorted(str(p) for p in root.glob("train-*.tar"))
    n = 0
    for s in webdataset.WebDataset(urls, shardshuffle=False).decode("rgba8"):
        meta = s["meta.json"]
        key = layout.ObjectKey(meta["synset"], meta["model"])
        for v in range(meta["views"]):
            want = cv2.imread(str(layout.image_path(ours_tree, key, v)), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(s[f"image_{v:02d}.png"], want[..., [2, 1, 0, 3]])
            sil = cv2.imread(str(key.dir(ours_tree, layout.VIEW_DIR) / "silhouette" /
                                 f"{v:02d}.png"), cv2.IMREAD_UNCHANGED)
            grey = s[f"silhouette_{v:02d}.png"]  # "rgba8" of a greyscale PNG: 4 equal planes
            assert np.array_equal(grey[..., 0], sil) and (grey[..., 3] == 255).all()
        n += 1
    assert n == read_manifest(root / "train.json")["samples"]


def test_standard_hdf5_gives_the_batches_of_planar(layout_shards, ours_shards):  # noqa: F811
    def h5(root):
        loader = make_loader(HDF5Pairs(root / "train.h5", PairConfig(points=128), seed=1),
                             batch_size=4, num_workers=0, shuffle=False)
        return list(loader)
    assert_same(h5(ours_shards), h5(layout_shards("standard")))
