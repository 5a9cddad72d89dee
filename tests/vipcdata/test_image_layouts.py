"""``vipc shard --image-layout standard``: plain per-view PNGs that viewers and webdataset's own
decoders read as the image, the same samples and batches as the planar default."""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import webdataset
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import RELEASE_SPLIT, ours_shards, ours_tree, release_shards, release_tree, shard  # noqa: F401
from test_raw_images import assert_same, batches
from test_shards import all_shard_samples, check_against_tree

from vipcdata.cli import main as vipc
from vipcdata.loaders import HDF5Pairs, make_loader
from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.shards import ShardConfig
from vipcdata.streaming.pairs import PairConfig

STANDARD = ShardConfig(formats=("webdataset", "hdf5"), maxcount=1, image_size=0,
                       image_layout="standard")


@pytest.fixture(scope="module")
def standard_ours(ours_tree, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("standard_ours")
    shard(ours_tree, out, STANDARD)
    return out


@pytest.fixture(scope="module")
def standard_release(release_tree, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("standard_release")
    shard(release_tree, out, ShardConfig(maxcount=2, image_layout="standard",
                                         split=RELEASE_SPLIT))
    return out


def test_standard_round_trip_is_exact(ours_tree, ours_shards, standard_ours):  # noqa: F811
    for split in ("train", "test"):
        std, planar = all_shard_samples(standard_ours, split), all_shard_samples(ours_shards,
                                                                                 split)
        assert [s.key for s in std] == [s.key for s in planar]
        for s, p in zip(std, planar):
            assert s.standard and not p.standard and s.meta["schema_version"] == 5
            assert "image_boxes" not in s.meta and s.meta["image_layout"] == "standard"
            check_against_tree(s, ours_tree)
            for v in range(s.views):
                assert np.array_equal(s.planes(v), p.planes(v))
                assert np.array_equal(s.silhouette_bits(v), p.silhouette_bits(v))
    m = read_manifest(standard_ours / "train.json")
    assert m["sample_schema_version"] == m["config"]["sample_schema_version"] == 5
    assert m["config"]["image_layout"] == "standard"
    assert "image_layout" not in read_manifest(ours_shards / "train.json")["config"]


def test_webdataset_default_decoders_read_standard_images(ours_tree, standard_ours):  # noqa: F811
    """The library's own "rgba8" / "l8" decoders give the view's image and silhouette: the
    tree's files, in RGB(A) order."""
    from vipcdata import layout

    urls = sorted(str(p) for p in standard_ours.glob("train-*.tar"))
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
    assert n == read_manifest(standard_ours / "train.json")["samples"]


@pytest.mark.parametrize("pairs", [PairConfig(points=128), PairConfig.reference(points=300),
                                   PairConfig(points=128, background="white", image_size=48)])
def test_standard_and_planar_give_identical_batches(ours_shards, standard_ours, pairs):  # noqa: F811
    assert_same(batches(ours_shards, pairs), batches(standard_ours, pairs))
    uint8 = dict(image_dtype="uint8")
    assert_same(batches(ours_shards, pairs, **uint8), batches(standard_ours, pairs, **uint8))


def test_standard_identical_through_workers_hdf5_and_release(ours_shards, standard_ours,  # noqa: F811
                                                             release_shards, standard_release):
    pairs = PairConfig(points=128)
    assert_same(batches(ours_shards, pairs, workers=2), batches(standard_ours, pairs, workers=2))
    for p in (pairs, PairConfig.reference(points=300)):  # no silhouettes, 137 px resized
        assert_same(batches(release_shards, p), batches(standard_release, p))

    def h5(root):
        loader = make_loader(HDF5Pairs(root / "train.h5", pairs, seed=1), batch_size=4,
                             num_workers=0, shuffle=False)
        return list(loader)
    assert_same(h5(ours_shards), h5(standard_ours))


def test_standard_layout_options_and_cli(ours_tree, standard_ours, tmp_path):  # noqa: F811
    with pytest.raises(ValueError, match="image_layout"):
        ShardConfig(image_layout="tiled")
    with pytest.raises(ValueError, match="for PNG images"):
        ShardConfig(image_layout="standard", image_format="raw")
    res = CliRunner().invoke(vipc, ["shard", "--help"])
    assert res.exit_code == 0 and "Layout: <split>-NNNNNN.tar" in res.output \
        and "docs/FORMAT.md" in res.output
    out = tmp_path / "std"
    args = ["shard", "--src", str(ours_tree), "--out", str(out), "--image-size", "0",
            "--maxcount", "1", "--no-progress"]
    res = CliRunner().invoke(vipc, args + ["--image-layout", "standard"])
    assert res.exit_code == 0, res.output
    # The CLI writes what the API writes.
    assert (out / "train-000000.tar").read_bytes() == \
        (standard_ours / "train-000000.tar").read_bytes()
    res = CliRunner().invoke(vipc, args)  # a planar rerun into standard shards is refused
    assert res.exit_code != 0 and "other options" in res.output and "image_layout" in \
        res.output, res.output
    res = CliRunner().invoke(vipc, ["shard", "--src", str(ours_tree), "--out",
                                    str(tmp_path / "bad"), "--image-layout", "standard",
                                    "--image-format", "raw"])
    assert res.exit_code != 0 and "for PNG images" in res.output
    res = CliRunner().invoke(vipc, ["inspect", str(out), "--samples", "0"])
    assert res.exit_code == 0 and "(64, 64, 4) x 4 (uint8 RGBA, plain PNGs: the standard " \
        "layout)" in res.output, res.output
