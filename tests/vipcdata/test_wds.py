"""vipcdata.wds: our shards read by webdataset, wids and Hugging Face datasets give the arrays and
pairs that ShardStream gives, bit for bit; the snippets of docs/FORMAT.md "Reading our shards
elsewhere" run and agree."""

import os
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import webdataset
import wids

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import layout_shards, ours_shards, ours_tree, release_shards, release_tree, shard  # noqa: F401
from test_image_layouts import assert_same

from vipcdata import layout
from vipcdata import wds as vwds
from vipcdata.loaders import ShardStream, StreamConfig
from vipcdata.storage import codec
from vipcdata.storage.codec import SampleError
from vipcdata.storage.manifest import read_manifest
from vipcdata.streaming.pairs import PairConfig, PreparedObject

FORMAT_MD = Path(__file__).parents[2] / "docs" / "FORMAT.md"


def urls(root: Path, split: str = "train") -> list[str]:
    return [str(root / s["url"]) for s in read_manifest(root / f"{split}.json")["shardlist"]]


def stream_objects(root: Path, split: str = "train"):
    """The ObjectSamples a ShardStream decodes, in manifest order (one reader, no shuffle)."""
    stream = ShardStream(root / f"{split}.json", StreamConfig(mode="once", shuffle=False),
                         rank=0, world_size=1)
    return list(stream._objects(0, 0, 1, 0))


def assert_is_stream_object(got: dict, obj) -> None:
    """``got`` (decode_sample's dict) holds what the stream's pairs take from ``obj``: each
    view as PreparedObject decodes it, the clouds, the cameras (derived ones for the release)."""
    prepared = PreparedObject(obj, PairConfig(image_size=0))
    size = int(obj.meta["image_size"])
    assert got["__key__"] == obj.key and got["meta"] == obj.meta
    assert got["image"].shape == (obj.views, size, size, int(obj.meta["image_channels"]))
    assert got["image"].dtype == np.uint8 and got["metadata"].dtype == np.float64
    assert np.array_equal(got["metadata"], obj.metadata)
    assert ("silhouette" in got) == (obj.silhouettes is not None)
    for v in range(obj.views):
        prepared.reserve(v)
        crop, (y0, x0), _, bits = prepared.view(v)
        full = np.zeros((crop.shape[0], size, size), np.uint8)
        full[:, y0:y0 + crop.shape[1], x0:x0 + crop.shape[2]] = crop
        assert np.array_equal(got["image"][v].transpose(2, 0, 1), full)
        if obj.silhouettes is not None:
            sil = got["silhouette"][v]
            assert set(np.unique(sil)) <= {0, 255}
            assert np.array_equal(np.packbits(sil > 0, axis=-1), bits)
        for name, want in (("partial", obj.partial_view(v)), ("gt", obj.gt_view(v))):
            assert got[name][v].dtype == np.float32 and np.array_equal(got[name][v], want)
        K, R, t = prepared.camera(v)
        for name, want in (("K", K), ("R", R), ("t", t)):
            assert got[name][v].dtype == np.float64 and np.array_equal(got[name][v], want)


def assert_same_arrays(a: dict, b: dict) -> None:
    keys = [k for k in a if not k.startswith("__")]
    assert keys == [k for k in b if not k.startswith("__")]
    for k in keys:
        if k == "meta":
            assert a[k] == b[k]
        elif isinstance(a[k], list):
            assert len(a[k]) == len(b[k]) and all(x.dtype == y.dtype and np.array_equal(x, y)
                                                  for x, y in zip(a[k], b[k])), k
        else:
            assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


@pytest.fixture
def layouts(layout_shards):  # noqa: F811
    return {name: layout_shards(name) for name in ("planar", "raw", "standard")}


def test_webdataset_decode_sample_is_the_stream_on_every_layout(layouts, ours_tree):  # noqa: F811
    decoded = {}
    for name, root in layouts.items():
        for split in ("train", "test"):
            got = list(webdataset.WebDataset(urls(root, split), shardshuffle=False)
                       .map(vwds.decode_sample))
            objs = stream_objects(root, split)
            assert len(got) == len(objs) == read_manifest(root / f"{split}.json")["samples"]
            for g, obj in zip(got, objs):
                assert_is_stream_object(g, obj)
                assert g["__url__"].endswith(".tar")
            decoded[name, split] = got
    for split in ("train", "test"):  # the same arrays whatever the layout
        for other in ("raw", "standard"):
            for a, b in zip(decoded["planar", split], decoded[other, split]):
                a, b = dict(a, meta=None), dict(b, meta=None)  # metas name their layouts
                assert_same_arrays(a, b)
    for g in decoded["planar", "train"]:  # and the tree's own files
        meta = g["meta"]
        key = layout.ObjectKey(meta["synset"], meta["model"])
        for v in range(meta["views"]):
            bgra = cv2.imread(str(layout.image_path(ours_tree, key, v)), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(g["image"][v], bgra[..., [2, 1, 0, 3]])
            assert np.array_equal(g["partial"][v],
                                  layout.read_dat(layout.partial_path(ours_tree, key, v)))


def test_decode_sample_on_release_shards(layout_shards):  # noqa: F811
    """No silhouettes, no cameras.json: the cameras are derived as the loaders derive them."""
    for root in (layout_shards("planar", "release"), layout_shards("standard", "release")):
        got = list(webdataset.WebDataset(urls(root), shardshuffle=False).map(vwds.decode_sample))
        objs = stream_objects(root)
        assert got and len(got) == len(objs)
        for g, obj in zip(got, objs):
            assert obj.K is None and "silhouette" not in g
            assert_is_stream_object(g, obj)


@pytest.mark.parametrize("cfg", [PairConfig(points=128), PairConfig.reference(points=300),
                                 PairConfig(points=100, sampling="fps", stored_partial_points=64,
                                            background="white", image_size=48)])
def test_pairs_stage_gives_the_stream_batches(layouts, cfg):
    for name in ("planar", "raw"):
        root = layouts[name]
        got = list(webdataset.WebDataset(urls(root), shardshuffle=False)
                   .compose(vwds.pairs(cfg, seed=3, epoch=1)).batched(5))
        stream = ShardStream(root / "train.json", StreamConfig(
            batch_size=5, mode="once", shuffle=False, seed=3, pairs=cfg), rank=0, world_size=1)
        stream.set_epoch(1)
        want = list(stream)
        assert len(got) == len(want) > 1
        for g, w in zip(got, want):
            assert sorted(g) == sorted(w)
            assert_same([{k: g[k] for k in w}], [w])
    other = next(iter(webdataset.WebDataset(urls(layouts["planar"]), shardshuffle=False)
                      .compose(vwds.pairs(cfg, seed=3, epoch=2)).batched(5)))
    assert not torch.equal(other["partial"], got[0]["partial"])  # another epoch, other draws


def test_wids_index_gives_the_stream_objects(ours_shards, tmp_path):  # noqa: F811
    objs = stream_objects(ours_shards)
    ds = wids.ShardListDataset(str(ours_shards / "train.json"),
                               transformations=[vwds.decode_sample], cache_dir=str(tmp_path))
    assert len(ds) == len(objs) == read_manifest(ours_shards / "train.json")["samples"]
    for i in (3, 0, len(ds) - 1, 1):  # random access, any order
        assert_is_stream_object(ds[i], objs[i])
    default = wids.ShardListDataset(str(ours_shards / "train.json"), cache_dir=str(tmp_path))
    with pytest.raises(SampleError, match=r"image_00\.png.*transformations=\[\] in wids"):
        vwds.decode_sample(default[0])  # its default transformation decodes PNGs to PIL


def test_decode_sample_refuses_images_decoded_by_the_reader(ours_shards):  # noqa: F811
    sample = next(iter(webdataset.WebDataset(urls(ours_shards), shardshuffle=False)
                       .decode("rgb8")))
    with pytest.raises(SampleError, match=r"field 'image_00\.png' was decoded to ndarray"):
        vwds.decode_sample(sample)


def test_webdataset_lower_cased_camera_fields_are_not_lost(ours_shards):  # noqa: F811
    """webdataset hands K.npy over as k.npy: our own decoder refuses a sample of cameras.json
    without it (rather than deriving other cameras), decode_sample maps the names back."""
    sample = next(iter(webdataset.WebDataset(urls(ours_shards), shardshuffle=False)))
    assert "k.npy" in sample and "K.npy" not in sample
    with pytest.raises(SampleError, match="missing field 'K.npy'"):
        codec.decode_sample(sample)
    assert np.array_equal(vwds.decode_sample(sample)["K"], stream_objects(ours_shards)[0].K)


@pytest.fixture(scope="module")
def hf_datasets(tmp_path_factory):
    """Hugging Face datasets, with its caches in a temporary folder and the Hub offline."""
    os.environ.setdefault("HF_HOME", str(tmp_path_factory.mktemp("hf_home")))
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import datasets

    return datasets


def test_hugging_face_datasets_give_the_stream_objects(hf_datasets, layouts, tmp_path):
    datasets = hf_datasets
    for name in ("planar", "raw"):
        root = layouts[name]
        objs = stream_objects(root)
        stream = datasets.load_dataset("webdataset", data_files={"train": urls(root)},
                                       split="train", streaming=True).decode(False)
        rows = list(stream.map(vwds.decode_sample, remove_columns=stream.column_names))
        assert len(rows) == len(objs)
        for row, obj in zip(rows, objs):
            assert_is_stream_object(row, obj)
        table = datasets.load_dataset("webdataset", data_files={"train": urls(root)},
                                      split="train", cache_dir=str(tmp_path / name))
        table = table.cast(datasets.Features({
            k: datasets.Image(decode=False) if isinstance(f, datasets.Image) else f
            for k, f in table.features.items()}))
        assert len(table) == len(objs)
        for i in (2, 0):
            assert_is_stream_object(vwds.decode_sample(table[i]), objs[i])


def format_snippets() -> list[str]:
    text = FORMAT_MD.read_text()
    section = text.split("## Reading our shards elsewhere", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_format_md_snippets_run_and_agree(ours_shards, hf_datasets, tmp_path, monkeypatch,  # noqa: F811
                                          capsys):
    snippets = format_snippets()
    assert len(snippets) == 4  # webdataset, wids, Hugging Face, tarfile
    (tmp_path / "shards").symlink_to(ours_shards)
    monkeypatch.chdir(tmp_path)
    objs = stream_objects(ours_shards)
    first = vwds.decode_sample(next(iter(webdataset.WebDataset(urls(ours_shards),
                                                               shardshuffle=False))))
    spaces = []
    for i, code in enumerate(snippets):
        space: dict = {}
        exec(compile(code, f"{FORMAT_MD.name} snippet {i + 1}", "exec"), space)
        spaces.append(space)
    web, wid, hf, plain = spaces
    assert_is_stream_object(web["sample"], objs[0])
    assert capsys.readouterr().out.startswith(objs[0].key)
    assert web["batch"]["image"].shape == (8, 3, 224, 224) and web["batch"]["partial"].shape == \
        (8, 128, 3)
    assert_is_stream_object(wid["obj"], objs[3])
    assert all(len(o.listed_views) == 4 for o in objs)  # 2 objects: 8 pairs
    assert wid["batch"]["partial"].shape == (8, 128, 3) and len(wid["batch"]["model"]) == 8
    assert_is_stream_object(hf["row"], objs[0])
    assert_is_stream_object(hf["obj"], objs[3])
    assert len(plain["images"]) == len(plain["partials"]) == first["meta"]["views"]
    for v, (img, part) in enumerate(zip(plain["images"], plain["partials"])):
        assert np.array_equal(img, first["image"][v]) and np.array_equal(part,
                                                                         first["partial"][v])
    assert np.array_equal(plain["silhouette"], first["silhouette"][0])


def test_decode_sample_gives_depth_maps_of_depth_shards(ours_tree, tmp_path):  # noqa: F811
    """`vipc shard --depth` at another image size: camera z of every view (the tree's codes
    decoded) with the depth maps' own intrinsics, which differ from the images'."""
    from vipcdata.images import decode_depth
    from vipcdata.storage.shards import ShardConfig

    shard(ours_tree, tmp_path, ShardConfig(maxcount=4, image_size=32, depth=True))
    got = list(webdataset.WebDataset(urls(tmp_path), shardshuffle=False).map(vwds.decode_sample))
    objs = stream_objects(tmp_path)
    assert got and len(got) == len(objs)
    for g, obj in zip(got, objs):
        assert_is_stream_object(g, obj)
        assert g["image"].shape[1:3] == (32, 32) and g["depth"].shape[1:] == (64, 64)
        assert g["depth"].dtype == np.float32 and g["depth_K"].dtype == np.float64
        key = layout.ObjectKey(obj.synset, obj.model)
        for v in range(obj.views):
            code = cv2.imread(str(key.dir(ours_tree, layout.VIEW_DIR) / "depth" /
                                  f"{v:02d}.png"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(g["depth"][v], decode_depth(code, *obj.depth_range(v)))
            assert np.array_equal(g["depth_K"][v], obj.depth_camera(v))
            assert not np.array_equal(g["depth_K"][v], g["K"][v])
    sample = next(iter(webdataset.WebDataset(urls(tmp_path), shardshuffle=False)))
    del sample["depth_k.npy"]  # lost: the depth maps must not take the images' K
    with pytest.raises(SampleError, match="missing field 'depth_K.npy'"):
        vwds.decode_sample(sample)
