"""vipc shard / inspect: round trips, determinism, resume, bad input, the public-release layout."""

import itertools
import json
import pickle
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import (OURS_CFG, OURS_SHARDS, make_ours, ours_shards, ours_tree,  # noqa
                          release_tree, shard)

from vipcdata import layout
from vipcdata.storage import codec
from vipcdata.cli import main as vipc
from vipcdata.storage.hdf5 import HDF5Objects
from vipcdata.storage.check import inspect_path
from vipcdata.storage.errors import ShardError
from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.shards import ShardConfig, parse_size, shuffled_order
from vipcdata.storage.tar_reader import iter_tar


def tar_samples(path):
    with open(path, "rb") as f:
        return [codec.decode_sample(raw, str(path)) for raw in iter_tar(f, str(path))]


def all_shard_samples(out: Path, split: str):
    m = read_manifest(out / f"{split}.json")
    return [s for rec in m["shardlist"] for s in tar_samples(out / rec["url"])]


def file_bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def check_against_tree(sample, root: Path):
    key = layout.ObjectKey(sample.synset, sample.model)
    cams = json.loads((key.dir(root, layout.VIEW_DIR) / "cameras.json").read_text())
    assert sample.views == len(cams["views"]) == OURS_CFG.views
    assert sample.listed_views == list(range(OURS_CFG.views))
    assert sample.meta["category"] == layout.CATEGORY_NAMES[key.synset]
    for v, view in enumerate(cams["views"]):
        assert np.array_equal(sample.partial_view(v), layout.read_dat(
            layout.partial_path(root, key, v)))
        assert np.array_equal(sample.gt_view(v), layout.read_dat(layout.gt_path(root, key, v)))
        img = cv2.imread(str(layout.image_path(root, key, v)), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(sample.image(v), img)
        sil = cv2.imread(str(key.dir(root, layout.VIEW_DIR) / "silhouette" / f"{v:02d}.png"),
                         cv2.IMREAD_UNCHANGED)
        assert np.array_equal(sample.silhouette(v), sil)
        for name in ("K", "R", "t"):
            assert np.array_equal(getattr(sample, name)[v], np.array(view[name]))
        assert np.array_equal(sample.metadata[v], [view["azimuth"], view["elevation"],
                                                   view["inplane"], view["distance_ratio"],
                                                   view["fov"]])


def test_round_trip_is_exact(ours_tree, ours_shards):
    lists = {s: {k for k, _ in layout.read_list(ours_tree / f"{s}_list.txt")}
             for s in ("train", "test")}
    for split in ("train", "test"):
        samples = all_shard_samples(ours_shards, split)
        assert {(s.synset, s.model) for s in samples} == \
            {(k.synset, k.model) for k in lists[split]}
        for s in samples:
            assert "." not in s.key and "/" not in s.key
            check_against_tree(s, ours_tree)
        h5 = HDF5Objects(ours_shards / f"{split}.h5")
        assert h5.keys == [s.key for s in samples]
        for k in range(len(h5)):
            check_against_tree(h5[k], ours_tree)
    m = read_manifest(ours_shards / "train.json")
    assert m["__kind__"] == "wids-shard-index-v1"
    assert [r["nsamples"] for r in m["shardlist"]] == [1] * 6
    assert m["pairs"] == 6 * OURS_CFG.views
    assert {c["name"]: c["samples"] for c in m["categories"].values()} == \
        {"airplane": 3, "chair": 2, "car": 1}
    assert all(r["url"] == f"train-{i:06d}.tar" for i, r in enumerate(m["shardlist"]))


def test_tar_members_are_deterministic_and_pickle_free(ours_shards):
    import tarfile

    with tarfile.open(ours_shards / "train-000000.tar") as tar:
        members = tar.getmembers()
        payloads = {m.name: tar.extractfile(m).read() for m in members}
    assert all(m.mtime == 0 and m.uid == 0 and m.gid == 0 and m.uname == "" for m in members)
    suffixes = [m.name.partition(".")[2] for m in members]
    assert suffixes[0] == "meta.json"
    assert all(s.endswith((".npy", ".png", ".json")) for s in suffixes)
    for name, data in payloads.items():
        if name.endswith(".npy"):
            import io

            np.load(io.BytesIO(data), allow_pickle=False)  # raises on object arrays


def test_png_views_are_cropped_planes_read_straight_from_zlib(ours_tree, ours_shards):
    """Each view's PNG is a greyscale image of its RGB(A) planes cropped to the nonzero box
    (any viewer opens it); the zlib fast path and libpng agree, the box is tight, and
    PNGs of other kinds (filtered rows, colour) still decode, through cv2."""
    sample = all_shard_samples(ours_shards, "train")[0]
    tree_images = [np.ascontiguousarray(sample.planes(v)) for v in range(sample.views)]
    for v in range(sample.views):
        png = sample.images[v]
        y0, x0, h, w = sample.meta["image_boxes"][v]
        grey = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)  # libpng
        c = tree_images[v].shape[0]
        assert grey.shape == (c * h, w) and np.array_equal(codec.png_rows(png), grey)
        planes = tree_images[v]
        assert np.array_equal(planes[:, y0:y0 + h, x0:x0 + w], grey.reshape(c, h, w))
        outside = planes.copy()
        outside[:, y0:y0 + h, x0:x0 + w] = 0
        assert not outside.any() and h < planes.shape[1]  # only zeros left out: lossless
        for edge in (planes[:, y0], planes[:, y0 + h - 1], planes[:, :, x0],
                     planes[:, :, x0 + w - 1]):
            assert edge.any()  # tight
        sil = sample.silhouettes[v]
        bits = codec.png_rows(sil)
        assert np.array_equal(np.unpackbits(bits, axis=-1, count=planes.shape[2]) * 255,
                              cv2.imdecode(np.frombuffer(sil, np.uint8), cv2.IMREAD_UNCHANGED))
    check_against_tree(sample, ours_tree)
    # Filtered rows (libpng's adaptive filters) and colour PNGs: not for the fast path.
    planes = tree_images[0]
    y0, x0, h, w = sample.meta["image_boxes"][0]
    crop = np.ascontiguousarray(planes[:, y0:y0 + h, x0:x0 + w].reshape(-1, w))
    filtered = cv2.imencode(".png", crop, [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_PAETH])[1]
    assert codec.png_rows(filtered.tobytes()) is None
    assert codec.png_rows(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes()) is None
    images = list(sample.images)
    images[0] = filtered.tobytes()
    again = codec.make_sample(sample.key, sample.meta, sample.partial, sample.gt, sample.metadata,
                              sample.K, sample.R, sample.t, images, sample.silhouettes)
    assert np.array_equal(again.planes(0), planes)
    # A corrupt payload is one error naming the sample and field.
    bad = bytearray(sample.images[1])
    bad[60:80] = bytes(20)
    images[1] = bytes(bad)
    broken = codec.make_sample(sample.key, sample.meta, sample.partial, sample.gt,
                               sample.metadata, sample.K, sample.R, sample.t, images,
                               sample.silhouettes, "x.tar")
    with pytest.raises(codec.SampleError, match=rf"x\.tar: {sample.key}\.image_01\.png"):
        broken.planes(1)


def test_output_is_byte_identical_whatever_the_workers(ours_tree, ours_shards, tmp_path):
    shard(ours_tree, tmp_path / "w2", workers=2)
    assert file_bytes(tmp_path / "w2") == file_bytes(ours_shards)


def test_resume_keeps_finished_shards(ours_tree, ours_shards, tmp_path, monkeypatch):
    import vipcdata.storage.shards as shards_mod

    real = shards_mod._encode_task
    calls = []

    def interrupted(args):
        calls.append(args)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(args)

    monkeypatch.setattr(shards_mod, "_encode_task", interrupted)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        shard(ours_tree, out)
    monkeypatch.setattr(shards_mod, "_encode_task", real)
    finished = sorted(out.glob("train-*.tar"))
    assert [p.name for p in finished] == [f"train-{i:06d}.tar" for i in range(3)]
    assert not (out / "train.json").exists() and (out / "train.progress.jsonl").exists()
    assert not list(out.glob(".*.tmp"))  # the interrupted shard and HDF5 were removed
    stamps = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in finished}
    summary = shard(ours_tree, out)
    train = summary.splits[0]
    assert (train.resumed, train.written) == (3, 3)
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in finished} == stamps
    assert file_bytes(out) == file_bytes(ours_shards)
    again = shard(ours_tree, out)
    assert all(s.skipped for s in again.splits)


def test_other_options_are_refused(ours_tree, ours_shards, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(ours_shards, out)
    with pytest.raises(ValueError, match="other options.*maxcount"):
        shard(ours_tree, out, ShardConfig(formats=OURS_SHARDS.formats, maxcount=2, image_size=0))


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_malicious_pickle_is_refused_and_not_executed(tmp_path):
    root = make_ours(tmp_path / "tree")
    marker = tmp_path / "pwned"
    key = layout.complete_objects(root)[0]
    evil = layout.partial_path(root, key, 2)
    evil.write_bytes(pickle.dumps(_Evil(str(marker)), protocol=2))
    out = tmp_path / "out"
    log = []
    summary = shard_with_log(root, out, log)
    assert not marker.exists()
    assert summary.failed == 1
    fails = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert fails[0]["model"] == key.model and str(evil) in fails[0]["reason"]
    assert "refused" in fails[0]["reason"]
    keys = {s.model for split in ("train", "test") for s in all_shard_samples(out, split)}
    assert key.model not in keys and len(keys) == 8


def shard_with_log(root, out, log, cfg=OURS_SHARDS):
    from vipcdata.storage.shards import shard_tree

    return shard_tree(root, out, cfg, workers=1, progress=False, log=log.append)


def test_missing_files_are_reported_and_skipped(tmp_path):
    root = make_ours(tmp_path / "tree")
    keys = layout.complete_objects(root)
    layout.image_path(root, keys[0], 3).unlink()
    (layout.gt_path(root, keys[1], 1)).write_bytes(b"\x80\x02truncated")
    (keys[2].dir(root, layout.VIEW_DIR) / "silhouette" / "00.png").unlink()
    log = []
    summary = shard_with_log(root, tmp_path / "out", log)
    assert summary.failed == 3
    reasons = [f["reason"] for f in summary.failures]
    assert any(str(layout.image_path(root, keys[0], 3)) in r and "missing" in r for r in reasons)
    assert any(str(layout.gt_path(root, keys[1], 1)) in r and "unreadable" in r for r in reasons)
    assert any("silhouette/00.png" in r for r in reasons)
    assert sum(line.startswith("skipped: ") for line in log) == 3  # one line each, not silent
    assert "3 failed objects (see failures.jsonl)" in log[-1]


def test_corrupt_and_truncated_shards_give_clear_errors(ours_shards, tmp_path):
    data = (ours_shards / "train-000000.tar").read_bytes()
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardError, match=r"cut\.tar: truncated"):
        with open(cut, "rb") as f:
            list(iter_tar(f, str(cut)))
    second_header = 512 + -(-int(data[124:136].rstrip(b"\0 "), 8) // 512) * 512
    bad = bytearray(data)
    bad[second_header + 10: second_header + 40] = b"x" * 30  # inside its name field
    corrupt = tmp_path / "corrupt.tar"
    corrupt.write_bytes(bytes(bad))
    with pytest.raises(ShardError, match=r"corrupt\.tar: corrupt shard \(bad tar header"):
        with open(corrupt, "rb") as f:
            list(iter_tar(f, str(corrupt)))


def test_inspect_verifies_and_draws(ours_shards, tmp_path):
    out = tmp_path / "s"
    shutil.copytree(ours_shards, out)
    runner = CliRunner()
    res = runner.invoke(vipc, ["inspect", str(out), "--samples", "3"])
    assert res.exit_code == 0, res.output
    assert "6 samples, 24 pairs, 6 shards" in res.output and "sha256 verified" in res.output
    assert "partial       float32  (1024, 3)" in res.output
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[0] == 3 * 160
    path = out / "train-000003.tar"
    data = bytearray(path.read_bytes())
    data[2000] ^= 0xFF  # same size, different bytes
    path.write_bytes(bytes(data))
    res = runner.invoke(vipc, ["inspect", str(out / "train.json"), "--samples", "0"])
    assert res.exit_code == 1
    assert "train-000003.tar: sha256 differs from the manifest" in res.output
    report = inspect_path(out, samples=0, verify=False)
    assert report.ok  # sizes still match: only sha256 catches it


def test_cli_shard_release_layout(release_tree, tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(vipc, ["shard", "--src", str(release_tree), "--out", str(out),
                                    "--format", "both", "--split-lists",
                                    "train_list2.txt,test_list2.txt", "--maxsize", "200kB",
                                    "--categories", "airplane,chair", "--no-progress"])
    assert res.exit_code == 0, res.output
    listed = {}
    for split in ("train", "test"):
        for key, v in layout.read_list(release_tree / f"{split}_list2.txt"):
            listed.setdefault(split, {}).setdefault(key.model, []).append(v)
        m = read_manifest(out / f"{split}.json")
        assert m["pairs"] == sum(len(v) for v in listed[split].values())
        assert all(r["bytes"] <= 200_000 or r["nsamples"] == 1 for r in m["shardlist"])
        for s in all_shard_samples(out, split):
            key = layout.ObjectKey(s.synset, s.model)
            assert s.listed_views == sorted(listed[split][s.model])
            assert s.K is None and s.meta["cameras"] == "rendering_metadata"
            assert s.meta["source_image_size"] == 137 and s.image(0).shape == (224, 224, 4)
            assert s.silhouettes is None
            counts = [len(layout.read_dat(layout.partial_path(release_tree, key, v)))
                      for v in range(s.views)]
            assert s.meta["partial_counts"] == counts and len(set(counts)) > 1
            assert s.metadata[0, 4] == 25.0  # the file's fov column is kept as is
    res = CliRunner().invoke(vipc, ["shard", "--src", str(release_tree), "--out", str(out),
                                    "--categories", "nonsense"])
    assert res.exit_code != 0 and "no objects of nonsense" in res.output


def test_resize_keeps_transparent_colour_out(release_tree, tmp_path):
    from vipcdata.storage.tree import read_object

    key = layout.ObjectKey(*release_tree.joinpath("train_list2.txt").read_text()
                           .split("/")[:2])
    root = tmp_path / "tree"
    shutil.copytree(release_tree, root)
    src = cv2.imread(str(layout.image_path(root, key, 0)), cv2.IMREAD_UNCHANGED)
    assert src.shape == (137, 137, 4)
    src[src[..., 3] == 0, :3] = 255  # some renderers leave white under alpha 0
    cv2.imwrite(str(layout.image_path(root, key, 0)), src)
    img = read_object(root, key, image_size=224).images[0]
    assert img.shape == (224, 224, 4)
    # Premultiplied resizing: the hidden white neither shows in transparent pixels nor bleeds
    # into the object's edges.
    assert (img[img[..., 3] == 0][:, :3] == 0).all()
    edge = (img[..., 3] > 0) & (img[..., 3] < 255)
    naive = cv2.resize(src, (224, 224), interpolation=cv2.INTER_LINEAR)
    assert img[edge][:, :3].mean() < naive[edge][:, :3].mean() - 20
    assert np.abs(img[..., 3].astype(int) - naive[..., 3]).max() <= 1


def test_hdf5_only_and_webdataset_only(ours_tree, tmp_path):
    shard(ours_tree, tmp_path / "h", ShardConfig(formats=("hdf5",), image_size=0))
    assert not list((tmp_path / "h").glob("*.tar"))
    m = read_manifest(tmp_path / "h" / "train.json")
    assert m["shardlist"] == [] and m["samples"] == 6 and m["hdf5"] == "train.h5"
    assert len(HDF5Objects(tmp_path / "h" / "train.h5")) == 6


@pytest.mark.parametrize("text,value", [("1GB", 10 ** 9), ("64MiB", 2 ** 26), ("5e8", 5 * 10 ** 8),
                                        ("200kB", 200_000), ("0", 0)])
def test_parse_size(text, value):
    assert parse_size(text) == value


def test_parse_size_rejects_nonsense():
    with pytest.raises(ValueError, match="not a size"):
        parse_size("lots")


def test_release_lists_are_the_default_split_and_missing_objects_are_counted(release_tree, tmp_path):
    """A tree with train_list2.txt / test_list2.txt (the public release) is split by them without
    any flag, with the list and its counts said; listed objects the tree lacks are counted in one
    warning and left out."""
    tree = tmp_path / "tree"
    shutil.copytree(release_tree, tree)
    listed = {name: (tree / name).read_text().split("\n") for name in ("train_list2.txt", "test_list2.txt")}
    with open(tree / "test_list2.txt", "a") as f:
        f.write("\n02691156/not_here/03\n02691156/not_here/07")
    result = CliRunner().invoke(vipc, ["shard", "--src", str(tree), "--out", str(tmp_path / "shards"),
                                       "--no-progress"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    for split, lines in (("train", listed["train_list2.txt"]), ("test", listed["test_list2.txt"])):
        objects = len({line.rsplit("/", 1)[0] for line in lines})
        said = f"{split}: {split}_list2.txt, {objects} objects, {len(lines)} pairs"
        assert said in result.output
        assert json.loads((tmp_path / "shards" / f"{split}.json").read_text())["pairs"] == len(lines)
    assert "test_list2.txt, 2 objects, 4 pairs; WARNING: 1 listed objects (2 pairs) are not in the tree" \
        in result.output


def test_sample_keys_round_trip_custom_categories():
    from vipcdata.storage.codec import key_synset, sample_key

    for synset, model in (("02691156", "a.b/c"), ("my_chairs", "scan_0"), ("odd%5F_x", "m")):
        key = sample_key(synset, model)
        assert "." not in key and "/" not in key and key_synset(key) == synset
    assert sample_key("02691156", "m_1") == "02691156_m_1"  # ViPC keys unchanged


def test_depth_maps_are_stored_cropped_and_decode_to_the_tree(ours_tree, ours_shards, tmp_path):
    """`vipc shard --depth`: each view's depth codes cropped to their box, the range and the
    generation seed in meta, K of the depth maps when the images are resized; the same in
    HDF5. Without --depth nothing of it is written (default shards stay as they were)."""
    from vipcdata.images import decode_depth

    for size in (0, 96):
        out = tmp_path / f"depth{size}"
        shard(ours_tree, out, ShardConfig(formats=("webdataset", "hdf5"), image_size=size,
                                          depth=True))
        assert read_manifest(out / "train.json")["config"]["depth"] is True
        tar = all_shard_samples(out, "train")
        h5 = HDF5Objects(out / "train.h5")
        assert len(tar) == len(h5)
        for k, sample in enumerate(tar):
            key = layout.ObjectKey(sample.synset, sample.model)
            cams = json.loads((key.dir(ours_tree, layout.VIEW_DIR) / "cameras.json").read_text())
            assert sample.meta["generation_seed"] == OURS_CFG.seed
            assert sample.meta["depth_size"] == OURS_CFG.size
            assert (sample.depth_K is None) == (size == 0)
            for v, view in enumerate(cams["views"]):
                code = cv2.imread(str(key.dir(ours_tree, layout.VIEW_DIR) / "depth" /
                                      f"{v:02d}.png"), cv2.IMREAD_UNCHANGED)
                near, far = view["depth_near"], view["depth_far"]
                assert sample.depth_range(v) == (near, far)
                crop, (y0, x0) = sample.depth_codes(v)
                assert crop.shape != code.shape and all(  # the tight box
                    edge.any() for edge in (crop[0], crop[-1], crop[:, 0], crop[:, -1]))
                assert np.array_equal(sample.depth(v), decode_depth(code, near, far))
                assert np.array_equal(h5[k].depth(v), sample.depth(v))
                png = sample.depths[v]  # a PNG any reader opens, read here by libpng
                assert np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8),
                                                   cv2.IMREAD_UNCHANGED), crop)
                assert np.array_equal(sample.depth_camera(v), np.array(view["K"]))
                assert np.array_equal(h5[k].depth_camera(v), np.array(view["K"]))
    plain = all_shard_samples(ours_shards, "train")[0]
    assert not plain.has_depth and "generation_seed" not in plain.meta
    assert "depth" not in read_manifest(ours_shards / "train.json")["config"]
    with pytest.raises(codec.SampleError, match="no depth maps.*vipc shard --depth"):
        plain.depth(0)


def test_depth_from_a_tree_without_depth_maps_is_one_error_naming_it(release_tree, tmp_path):
    res = CliRunner().invoke(vipc, ["shard", "--src", str(release_tree), "--out",
                                    str(tmp_path / "out"), "--depth", "--no-progress"])
    assert res.exit_code == 2
    assert str(release_tree) in res.output and "no depth maps" in res.output
    assert not (tmp_path / "out" / "train.json").exists()


def test_objects_go_into_the_shards_in_a_fixed_shuffled_order_unless_listed(ours_tree, tmp_path):
    """The default order is shuffled_order's (categories interleaved, the same for any worker
    count); --order listed keeps the split's sorted order. Same samples, same bytes per sample."""
    from vipcdata.storage.tree import split_items

    runs = {}
    for name, cfg, workers in (("shuffled", ShardConfig(image_size=0), 1),
                               ("shuffled-2", ShardConfig(image_size=0), 2),
                               ("listed", ShardConfig(image_size=0, order="listed"), 1)):
        shard(ours_tree, tmp_path / name, cfg, workers=workers)
        runs[name] = all_shard_samples(tmp_path / name, "train")
    items = split_items(ours_tree, ShardConfig().split)["train"]
    keys = {name: [(s.synset, s.model) for s in samples] for name, samples in runs.items()}
    assert keys["listed"] == [(k.synset, k.model) for k, _ in items] == sorted(keys["listed"])
    assert keys["shuffled"] == [(k.synset, k.model) for k, _ in shuffled_order("train", items)]
    assert keys["shuffled"] != keys["listed"] and sorted(keys["shuffled"]) == keys["listed"]
    assert file_bytes(tmp_path / "shuffled") == file_bytes(tmp_path / "shuffled-2")
    listed = {(s.synset, s.model): s for s in runs["listed"]}
    for s in runs["shuffled"]:
        assert np.array_equal(s.partial, listed[(s.synset, s.model)].partial)
    assert read_manifest(tmp_path / "shuffled" / "train.json")["config"]["order"] == "shuffled"
    assert "order" not in read_manifest(tmp_path / "listed" / "train.json")["config"]
    # a rerun with the other order is refused, not mixed into the finished shards
    with pytest.raises(ValueError, match="order"):
        shard(ours_tree, tmp_path / "listed", ShardConfig(image_size=0))


def test_shuffled_order_interleaves_categories_and_keeps_relative_order():
    """8 categories x 64 objects: sorted, each category is one run of 64; shuffled, no run of
    one category is longer than a few objects. Dropping objects leaves the others' order."""
    items = [(layout.ObjectKey(f"{c:08d}", f"m{i:03d}"), None) for c in range(8) for i in range(64)]
    order = shuffled_order("train", items)
    assert shuffled_order("train", list(reversed(items))) == order  # depends on the keys only
    cats = [k.synset for k, _ in order]
    longest = max(len(list(g)) for _, g in itertools.groupby(cats))
    assert longest <= 8
    firsts = {k.synset for k, _ in order[:64]}  # the first eighth holds every category
    assert len(firsts) == 8
    kept = [it for it in items if it[0].model != "m007"]
    assert shuffled_order("train", kept) == [it for it in order if it[0].model != "m007"]
    assert shuffled_order("test", items) != order
