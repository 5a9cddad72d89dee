"""vipcdata.loaders / pairs: the batch contract, frames, cameras, distribution, epochs, resume."""

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _reference import naive_farthest_point_indices
from _shards_data import ours_shards, ours_tree, release_shards, release_tree  # noqa: F401

from vipcdata import layout
from vipcdata.storage.codec import SampleError
from vipcdata.storage.errors import ShardError
from vipcdata.storage.tree import ReleaseCameras
from vipcdata.streaming.collate import collate_pairs
from vipcdata.streaming.hdf5_dataset import HDF5Pairs
from vipcdata.streaming.loaders import make_loader
from vipcdata.streaming.pairs import PairConfig
from vipcdata.streaming.reference import ReferenceTreeDataset
from vipcdata.streaming.shardlist import ShardInfo, reader_segments
from vipcdata.streaming.stream import ShardStream, StreamConfig

SMALL = PairConfig(points=256)


def batches(stream, workers=0, **loader_kw):
    if workers == 0 and not loader_kw:
        return list(stream)
    return list(make_loader(stream, num_workers=workers, **loader_kw))


def pair_ids(batch_list):
    return [(m, int(p), int(i)) for b in batch_list
            for m, p, i in zip(b["model"], b["view_partial"], b["view_image"])]


def test_batch_contract(ours_shards):
    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=5, pairs=SMALL))
    for b in (next(iter(stream)), next(iter(make_loader(stream, num_workers=1)))):
        shapes = {"partial": (5, 256, 3), "gt": (5, 256, 3), "image": (5, 3, 224, 224),
                  "silhouette": (5, 1, 224, 224), "K": (5, 3, 3), "R": (5, 3, 3), "t": (5, 3)}
        for key, shape in shapes.items():
            assert b[key].shape == shape and b[key].dtype == torch.float32, key
        for key in ("view_partial", "view_image"):
            assert b[key].shape == (5,) and b[key].dtype == torch.int64
        assert all(isinstance(x, str) and len(x) == 8 for x in b["category"])
        assert all(isinstance(x, str) for x in b["model"])
        assert 0.0 <= b["image"].min() and b["image"].max() <= 1.0 and b["image"].max() > 0.3
        assert set(b["silhouette"].unique().tolist()) == {0.0, 1.0}
        assert torch.allclose(b["gt"].mean(1), torch.zeros(5, 3), atol=1e-5)
        assert torch.allclose(b["gt"].norm(dim=-1).max(1).values, torch.ones(5), atol=1e-5)


def projected_inside(b, j, cams=None, source_size=64):
    """Share of GT points of pair j whose projection falls in the silhouette, dilated by one
    pixel of the rendered (source) resolution: silhouettes are ray hits at pixel centres."""
    K, R, t = cams if cams is not None else (b["K"][j], b["R"][j], b["t"][j])
    pts = b["gt"][j].double() @ R.double().T + t.double()
    uv = pts[:, :2] / pts[:, 2:] * torch.stack([K[0, 0], K[1, 1]]).double() + \
        torch.stack([K[0, 2], K[1, 2]]).double()
    size = b["silhouette"].shape[-1]
    r = -(-size // source_size)
    sil = cv2.dilate(b["silhouette"][j, 0].numpy(), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    u, v = (uv.round().long().clamp(0, size - 1).numpy().T)
    inside = sil[v, u] & (uv.min(1).values >= -0.5).numpy() & (uv.max(1).values < size).numpy()
    return float(inside.mean()) if (pts[:, 2] > 0).all() else 0.0


@pytest.mark.parametrize("policy", ["random", "aligned"])
@pytest.mark.parametrize("image_size", [0, 224])
def test_camera_projects_gt_into_silhouette(ours_shards, policy, image_size):
    cfg = PairConfig(points=256, policy=policy, image_size=image_size)
    b = next(iter(ShardStream(ours_shards / "train.json",
                              StreamConfig(batch_size=24, pairs=cfg, mode="once"))))
    assert b["image"].shape[-1] == (image_size or 64)
    scores = [projected_inside(b, j) for j in range(24)]
    assert min(scores) > 0.99, scores
    # The check can fail: a camera turned by 90 degrees about the vertical misses.
    yaw = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    turned = [projected_inside(b, j, (b["K"][j], b["R"][j] @ yaw, b["t"][j])) for j in range(24)]
    assert np.mean(turned) < 0.9, turned


def test_release_camera_from_metadata(release_shards):
    b = next(iter(ShardStream(release_shards / "train.json",
                              StreamConfig(batch_size=8, pairs=SMALL))))
    assert b["image"].shape == (8, 3, 224, 224)
    assert min(projected_inside(b, j, source_size=137) for j in range(8)) > 0.99
    # The file's fov column (25) is not what the images were rendered with.
    wrong = PairConfig(points=256, release_cameras=ReleaseCameras(use_file_fov=True))
    b = next(iter(ShardStream(release_shards / "train.json",
                              StreamConfig(batch_size=8, pairs=wrong))))
    assert max(projected_inside(b, j, source_size=137) for j in range(8)) < 0.9


def test_silhouette_fallbacks_for_the_release(release_shards):
    # No stored silhouettes: alpha >= 128; RGB images without alpha: non-black pixels.
    from vipcdata.storage.hdf5 import HDF5Objects
    from vipcdata.streaming.pairs import PreparedObject

    s = HDF5Objects(release_shards / "train.h5")[0]
    img = s.image(0)  # BGRA
    crop, (y0, x0), sil, bits = PreparedObject(s, PairConfig()).view(0)
    assert sil is None and np.array_equal(np.unpackbits(bits, axis=-1, count=img.shape[1]),
                                          (img[..., 3] >= 128).astype(np.uint8))
    planes = img[..., [2, 1, 0, 3]].transpose(2, 0, 1)
    h, w = crop.shape[1:]
    assert np.array_equal(crop, planes[:, y0:y0 + h, x0:x0 + w]) and h < planes.shape[1]
    assert np.array_equal(s.planes(0), planes)
    # The same view as an RGB image on black: the silhouette is its non-black pixels.
    from vipcdata.storage import codec

    rgb_png, box = codec.plane_png(np.ascontiguousarray(planes[:3]))
    meta = {**s.meta, "image_channels": 3, "image_boxes": [box] + s.meta["image_boxes"][1:]}
    rgb = codec.make_sample(s.key, meta, s.partial, s.gt, s.metadata, s.K, s.R, s.t,
                            [rgb_png] + list(s.images)[1:], None)
    cfg = PairConfig()
    _, _, sil, bits = PreparedObject(rgb, cfg).view(0)
    want = planes[:3].max(axis=0) > cfg.black_threshold
    assert sil is None and np.array_equal(np.unpackbits(bits, axis=-1, count=planes.shape[2]),
                                          want) and 0 < want.mean() < 0.9


def nearest(a, b):
    return torch.cdist(a[None], b[None])[0].min(1).values


def test_partial_is_moved_into_the_image_frame(ours_shards, release_shards):
    for shards in (ours_shards, release_shards):
        b = next(iter(ShardStream(shards / "train.json",
                                  StreamConfig(batch_size=16, pairs=SMALL, mode="once"))))
        moved = [j for j in range(len(b["model"])) if b["view_partial"][j] != b["view_image"][j]]
        assert moved
        for j in moved:  # every partial point lies on the GT surface of the image view
            assert nearest(b["partial"][j], b["gt"][j]).max() < 0.15
        j = moved[0]  # control: a partial left in its own frame does not
        flipped = b["partial"][j] * torch.tensor([-1.0, 1.0, -1.0])
        assert nearest(flipped, b["gt"][j]).max() > 0.15


def test_aligned_pairs_keep_stored_points(ours_tree, ours_shards):
    b = next(iter(ShardStream(ours_shards / "train.json", StreamConfig(
        batch_size=8, shuffle=False, mode="once", pairs=PairConfig(points=256, policy="aligned",
                                                                   image_size=0)))))
    assert torch.equal(b["view_partial"], b["view_image"])
    for j in range(8):
        key = layout.ObjectKey(b["category"][j], b["model"][j])
        v = int(b["view_partial"][j])
        gt = layout.read_dat(layout.gt_path(ours_tree, key, v)).astype(np.float64)
        part = layout.read_dat(layout.partial_path(ours_tree, key, v)).astype(np.float64)
        mean, scale = gt.mean(0), np.linalg.norm(gt - gt.mean(0), axis=1).max()
        assert np.allclose(b["partial"][j].numpy(), (part - mean) / scale, atol=1e-6)
        assert np.allclose(b["gt"][j].numpy(), (gt - mean) / scale, atol=1e-6)
        img = cv2.imread(str(layout.image_path(ours_tree, key, v)), cv2.IMREAD_UNCHANGED)
        rgb = img[..., 2::-1].astype(np.float64) * img[..., 3:] / 255.0 / 255.0
        assert np.abs(b["image"][j].permute(1, 2, 0).numpy() - rgb).max() <= 1 / 255 + 1e-6


def test_reference_preset_matches_the_file_by_file_reader(ours_tree, ours_shards):
    cfg = PairConfig.reference(image_size=0)
    stream = ShardStream(ours_shards / "train.json",
                         StreamConfig(batch_size=24, pairs=cfg, mode="once", shuffle=False))
    b = next(iter(stream))
    assert b["partial"].shape == (24, 3500, 3)
    assert torch.equal(b["partial"][:, 0], b["partial"][:, 1])  # np.repeat: each point in place
    items = layout.read_list(ours_tree / "train_list.txt")
    ref = ReferenceTreeDataset(ours_tree, items, image_size=64)
    index = {(k.model, v): n for n, (k, v) in enumerate(items)}
    random_views = set()
    for j in range(24):
        key, p = items[index[(b["model"][j], int(b["view_partial"][j]))]]
        ref_pair = ref.pair(key, p, int(b["view_image"][j]))  # the same pair, file by file
        assert torch.allclose(b["partial"][j], ref_pair["partial"], atol=2e-6)
        assert torch.allclose(b["gt"][j], ref_pair["gt"], atol=2e-6)
        assert torch.equal(b["image"][j], ref_pair["image"])  # alpha dropped, / 255
        random_views.add(int(b["view_image"][j]) == int(b["view_partial"][j]))
    assert random_views == {True, False}  # image views are drawn, not aligned


def test_epochs_reshuffle_and_repeat(ours_shards):
    stream = ShardStream(ours_shards / "train.json",
                         StreamConfig(batch_size=4, mode="once", buffer=16, pairs=SMALL))
    stream.set_epoch(0)
    e0 = pair_ids(batches(stream))
    e0_again = pair_ids(batches(stream))
    stream.set_epoch(1)
    e1 = pair_ids(batches(stream))
    assert e0 == e0_again
    assert e0 != e1
    assert sorted(x[:2] for x in e0) == sorted(x[:2] for x in e1)  # each pair once per epoch
    assert len(e0) == 24 and len(set(x[:2] for x in e0)) == 24
    assert [x[2] for x in sorted(e0)] != [x[2] for x in sorted(e1)]  # image views redrawn


def test_reader_segments_split_samples_evenly():
    shards = [ShardInfo(f"s{i}", n, 4 * n) for i, n in enumerate([3, 1, 4, 1, 5])]
    order = [4, 0, 2, 1, 3]
    segs = [reader_segments(shards, order, k, 4) for k in range(4)]
    sizes = [sum(b - a for _, a, b in s) for s in segs]
    assert sizes == [3, 4, 3, 4]
    covered = sorted((j, x) for s in segs for j, a, b in s for x in range(a, b))
    assert covered == sorted((j, x) for j, sh in enumerate(shards) for x in range(sh.samples))
    assert reader_segments(shards[:1], [0], 5, 8) == [(0, 2, 3)]  # fewer samples than readers
    # ... in once mode each sample goes to one reader only, the extra readers get nothing.
    once = [reader_segments(shards[:1], [0], k, 8, wrap=False) for k in range(8)]
    assert once[:3] == [[(0, 0, 1)], [(0, 1, 2)], [(0, 2, 3)]] and not any(once[3:])


@pytest.mark.parametrize("world,workers", [(1, 3), (2, 2)])
def test_once_mode_yields_each_pair_once_with_more_readers_than_samples(ours_shards, world, workers):
    """Fewer objects than ranks x workers (one category's objects among 4 readers or more): the
    union over ranks of what every worker yields holds each pair exactly once."""
    cfg = StreamConfig(batch_size=2, mode="once", shuffle=False, categories=("03001627",),
                       pairs=PairConfig(points=64, image_size=32))
    got = []
    for rank in range(world):
        stream = ShardStream(ours_shards / "train.json", cfg, rank=rank, world_size=world)
        got += pair_ids(batches(stream, workers))
    full = pair_ids(batches(ShardStream(ours_shards / "train.json", cfg)))
    assert len(set(full)) == len(full) and sorted(got) == sorted(full)
    objects = {m for m, _, _ in full}
    assert len(objects) < world * max(workers, 1)


@pytest.mark.parametrize("workers", [0, 2])
def test_exact_mode_equal_batches_disjoint_ranks(ours_shards, workers):
    cfg = StreamConfig(batch_size=3, pairs=PairConfig(points=64, image_size=32))
    seen, counts = [], []
    for rank in range(2):
        stream = ShardStream(ours_shards / "train.json", cfg, rank=rank, world_size=2)
        got = batches(stream, workers)
        counts.append(len(got))
        assert len(stream) == 24 // (2 * 3)
        assert all(len(b["model"]) == 3 for b in got)
        seen.append({m for b in got for m in b["model"]})
    assert counts == [4, 4]
    assert not seen[0] & seen[1]
    # The shard order, hence which rank sees which objects, changes with the epoch.
    stream = ShardStream(ours_shards / "train.json", cfg, rank=0, world_size=2)
    per_epoch = set()
    for epoch in range(4):
        stream.set_epoch(epoch)
        per_epoch.add(frozenset(m for b in batches(stream, workers) for m in b["model"]))
    assert len(per_epoch) > 1


def test_torchrun_two_ranks_uneven_shards(ours_shards, tmp_path):
    out = tmp_path / "ddp"
    out.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           "--master_port", str(29500 + os.getpid() % 1000),
           str(Path(__file__).parent / "_shards_ddp.py"), str(ours_shards / "train.json"),
           str(out)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(2)]
    assert len(json.loads((ours_shards / "train.json").read_text())["shardlist"]) % 4 != 0
    for e in range(2):
        n = [len(r["epochs"][e]) for r in ranks]
        assert n[0] == n[1] == ranks[0]["len"] == 4
        models = [{m for b in r["epochs"][e] for m, _ in b} for r in ranks]
        assert not models[0] & models[1]
    assert ranks[0]["epochs"][0] != ranks[0]["epochs"][1]


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_continues_where_it_stopped(ours_shards, workers):
    cfg = StreamConfig(batch_size=2, buffer=8, pairs=PairConfig(points=64, image_size=32))
    stream = ShardStream(ours_shards / "train.json", cfg)
    stream.set_epoch(3)
    full = batches(stream, workers)
    assert len(full) == 12
    for step in (1, 5, 11):
        stream.set_epoch(3, step)
        rest = batches(stream, workers)
        assert len(rest) == len(full) - step == len(stream)
        for a, b in zip(full[step:], rest):
            assert a["model"] == b["model"]
            for key in ("partial", "image", "R", "view_image"):
                assert torch.equal(a[key], b[key])


def test_resampled_mode_is_endless_or_sized(ours_shards):
    cfg = StreamConfig(batch_size=4, mode="resampled", pairs=PairConfig(points=64, image_size=32))
    got = list(itertools.islice(iter(ShardStream(ours_shards / "train.json", cfg)), 15))
    assert len(got) == 15  # more than the 6 batches an epoch holds
    sized = ShardStream(ours_shards / "train.json",
                        StreamConfig(batch_size=4, mode="resampled", epoch_batches=5,
                                     pairs=PairConfig(points=64, image_size=32)))
    assert len(sized) == 5 and len(batches(sized, 2)) == 5
    with pytest.raises(TypeError):
        len(ShardStream(ours_shards / "train.json", StreamConfig(mode="once")))


def test_plain_urls_and_pipe(ours_shards):
    m = json.loads((ours_shards / "train.json").read_text())
    urls = [f"pipe:cat {ours_shards / r['url']}" for r in m["shardlist"]]
    stream = ShardStream(urls, StreamConfig(batch_size=4, mode="resampled", epoch_batches=2,
                                            pairs=PairConfig(points=64, image_size=32)))
    assert len(batches(stream)) == 2
    with pytest.raises(ValueError, match="needs per-shard sample counts"):
        ShardStream(urls, StreamConfig())
    templ = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=4, mode="once",
                                                                 pairs=SMALL),
                        shard_url=f"pipe:cat {ours_shards}/{{name}}")
    assert len(pair_ids(batches(templ))) == 24


def test_hdf5_pairs_match_the_stream(ours_shards):
    cfg = PairConfig(points=256)
    stream = ShardStream(ours_shards / "train.json",
                         StreamConfig(batch_size=24, mode="once", shuffle=False, pairs=cfg))
    a = next(iter(stream))
    ds = HDF5Pairs(ours_shards / "train.h5", cfg)
    assert len(ds) == 24
    b = ds.collate([ds[k] for k in range(24)])
    for key in ("partial", "gt", "image", "silhouette", "K", "R", "t", "view_image"):
        assert torch.equal(a[key], b[key]), key
    assert a["model"] == b["model"]
    loader = make_loader(ds, batch_size=5, num_workers=2, drop_last=True)
    got = list(loader)
    assert len(got) == 4 and got[0]["image"].dtype == torch.float32


def test_fps_sampling_spreads_points(release_shards):
    def spread(cfg):
        b = next(iter(ShardStream(release_shards / "train.json",
                                  StreamConfig(batch_size=4, pairs=cfg, shuffle=False))))
        assert b["partial"].shape == (4, 48, 3)
        d = torch.cdist(b["partial"], b["partial"]) + torch.eye(48) * 10
        return d.min(-1).values.mean().item()

    assert spread(PairConfig(points=48, sampling="fps")) > 1.5 * spread(PairConfig(points=48))


def test_truncated_shard_raises_or_warns(ours_shards, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ours_shards, bad)
    data = (bad / "train-000002.tar").read_bytes()
    (bad / "train-000002.tar").write_bytes(data[: len(data) // 3])
    cfg = StreamConfig(batch_size=4, mode="once", shuffle=False, pairs=SMALL)
    with pytest.raises(ShardError, match=r"train-000002\.tar: truncated"):
        batches(ShardStream(bad / "train.json", cfg))
    got = batches(ShardStream(bad / "train.json", StreamConfig(
        batch_size=4, mode="exact", errors="warn", pairs=SMALL)))
    assert len(got) == 6  # the exact count still holds: the worker repeated to fill its quota
    assert "train-000002.tar: truncated" in capsys.readouterr().err
    (bad / "train-000002.tar").write_bytes(data)
    (bad / "train-000004.tar").write_bytes(data[:1024])  # ends on a member boundary
    with pytest.raises(ShardError, match="train-000004.tar: truncated"):
        batches(ShardStream(bad / "train.json", cfg))


def test_gt_sizes_must_agree_in_a_batch():
    pair = {"partial": np.zeros((4, 3), np.float32), "image": np.zeros((3, 2, 2), np.uint8),
            "image_at": (0, 0), "image_size": 2, "silhouette": np.zeros((2, 2), np.uint8), "K": np.eye(3), "R_world": np.eye(3),
            "t_world": np.zeros(3), "rotation": np.eye(3), "move": np.eye(3), "gt_index": None,
            "category": "x", "model": "m", "view_partial": 0, "view_image": 0, "fps_start": 0,
            "where": "test"}
    gts = [np.random.default_rng(0).random((n, 3), dtype=np.float32) for n in (5, 6)]
    pairs = [dict(pair, gt=g) for g in gts]
    with pytest.raises(SampleError, match="GT sizes differ"):
        collate_pairs(pairs, PairConfig(points=4))
    out = collate_pairs(pairs, PairConfig(points=4, gt_points=4, sampling="fps"))
    assert out["gt"].shape == (2, 4, 3)  # FPS to a common size works
    flat = [dict(pair, gt=np.zeros((5, 3), np.float32))]
    with pytest.raises(SampleError, match="test: view 00 GT is a single point"):
        collate_pairs(flat, PairConfig(points=4))


def test_category_filter_keeps_counts_and_split(ours_shards):
    cfg = StreamConfig(batch_size=2, categories=("airplane",), pairs=PairConfig(points=64,
                                                                              image_size=32))
    for workers in (0, 2):  # 2 or 4 readers for 3 airplanes (with 4, one repeats: documented)
        seen, counts = [], []
        for rank in range(2):
            stream = ShardStream(ours_shards / "train.json", cfg, rank=rank, world_size=2)
            got = batches(stream, workers)
            counts.append(len(got))
            assert {c for b in got for c in b["category"]} == {"02691156"}
            seen.append({m for b in got for m in b["model"]})
        assert counts == [3, 3]  # 3 airplanes x 4 views = 12 pairs -> 12 // (2 * 2)
        assert len(seen[0] | seen[1]) == 3
        assert workers or not seen[0] & seen[1]
    with pytest.raises(ValueError, match=r"train.json: no objects of lamp \(03636649\); it holds airplane"):
        ShardStream(ours_shards / "train.json", StreamConfig(categories=("lamp",)))


def test_category_filter_inside_mixed_shards(ours_tree, tmp_path):
    from _shards_data import shard

    from vipcdata.storage.shards import ShardConfig

    shard(ours_tree, tmp_path, ShardConfig(image_size=0))  # one shard, all categories
    once = ShardStream(tmp_path / "train.json", StreamConfig(
        batch_size=5, mode="once", categories=("chair",), pairs=SMALL))
    train = {k.model for k, _ in layout.read_list(ours_tree / "train_list.txt")}
    got = pair_ids(batches(once))
    assert len(got) == 8 and {m for m, _, _ in got} == {m for m in train if "chair" in m}
    exact = ShardStream(tmp_path / "train.json", StreamConfig(
        batch_size=2, categories=("car",), pairs=SMALL), rank=1, world_size=2)
    got = batches(exact)  # one car: 4 pairs -> 1 batch of 2 per rank
    assert len(got) == 1 and {m for b in got for m in b["model"]} == \
        {m for m in train if "car" in m}


def test_uint8_transport_converts_to_the_same_batch(ours_shards):
    from vipcdata.streaming.contract import to_float

    cfg = StreamConfig(batch_size=6, mode="once", shuffle=False, pairs=SMALL)
    direct = next(iter(ShardStream(ours_shards / "train.json", cfg)))
    small = next(iter(ShardStream(ours_shards / "train.json",
                                  StreamConfig(batch_size=6, mode="once", shuffle=False,
                                               pairs=SMALL, image_dtype="uint8"))))
    assert small["image"].dtype == torch.uint8 and small["silhouette_bits"].shape == (6, 1, 224, 28)
    for got in (to_float(small), to_float(small, device="cpu"),
                next(iter(make_loader(ShardStream(ours_shards / "train.json", cfg),
                                      num_workers=1, device="cpu")))):
        assert set(got) == set(direct)
        for key, value in direct.items():
            assert torch.equal(got[key], value) if torch.is_tensor(value) else got[key] == value


def test_fps_collation_against_a_naive_reference():
    from vipcdata.streaming.collate import normalise

    rng = np.random.default_rng(5)
    base = {"image": np.zeros((3, 2, 2), np.uint8), "image_at": (0, 0), "image_size": 2,
            "silhouette": np.zeros((2, 2), np.uint8),
            "K": np.eye(3), "R_world": np.eye(3), "t_world": np.zeros(3), "rotation": np.eye(3),
            "move": np.eye(3), "gt_index": None, "category": "x", "model": "m",
            "view_partial": 0, "view_image": 0, "where": "test"}
    sizes = [40, 16, 33, 16]  # clouds of exactly N = 16 points are kept whole, in order
    pairs = [dict(base, partial=rng.random((n, 3), dtype=np.float32),
                  gt=rng.random((20, 3), dtype=np.float32), fps_start=int(rng.integers(1000)))
             for n in sizes]
    out = collate_pairs(pairs, PairConfig(points=16, sampling="fps"))
    normed = normalise(pairs)[0]
    for b, (q, cloud) in enumerate(zip(pairs, normed)):
        start = q["fps_start"] % len(cloud)
        want = cloud if len(cloud) == 16 else cloud[naive_farthest_point_indices(cloud, 16, start)]
        assert np.array_equal(out["partial"][b].numpy(), want), b


def test_stored_partial_against_a_naive_reference(ours_shards):
    """``partial_stored``: every stored point, normalised like ``partial``, FPS from index 0 to
    K when longer, tiled when shorter; the same through the loader's worker transport."""
    from vipcdata.streaming.collate import normalise

    rng = np.random.default_rng(6)
    base = {"image": np.zeros((3, 2, 2), np.uint8), "image_at": (0, 0), "image_size": 2,
            "silhouette": np.zeros((2, 2), np.uint8),
            "K": np.eye(3), "R_world": np.eye(3), "t_world": np.zeros(3), "rotation": np.eye(3),
            "move": np.eye(3), "gt_index": None, "category": "x", "model": "m",
            "view_partial": 0, "view_image": 0, "where": "test", "fps_start": 7}
    sizes = [40, 16, 10]
    pairs = []
    for n in sizes:
        stored = rng.random((n, 3), dtype=np.float32)
        pairs.append(dict(base, partial=stored[:8], partial_stored=stored,
                          gt=rng.random((20, 3), dtype=np.float32)))
    out = collate_pairs(pairs, PairConfig(points=8, stored_partial_points=16))
    stored = normalise(pairs)[4]
    assert out["partial_stored_points"].tolist() == sizes
    for b, cloud in enumerate(stored):
        n = len(cloud)
        want = (cloud[naive_farthest_point_indices(cloud, 16, 0)] if n > 16
                else cloud[[i % n for i in range(16)]])
        assert np.allclose(out["partial_stored"][b].numpy(), want, atol=1e-6), b
    # through workers (uint8 transport, shared-memory slots): the same batch as in-process
    cfg = StreamConfig(batch_size=4, mode="once", shuffle=False,
                       pairs=PairConfig(points=64, stored_partial_points=300))
    direct = batches(ShardStream(ours_shards / "train.json", cfg))[0]
    moved = next(iter(make_loader(ShardStream(ours_shards / "train.json", cfg), num_workers=1)))
    assert direct["partial_stored"].shape == (4, 300, 3)
    assert torch.equal(moved["partial_stored"], direct["partial_stored"])
    assert torch.equal(moved["partial_stored_points"], direct["partial_stored_points"])
    assert "partial_stored" not in batches(ShardStream(ours_shards / "train.json", StreamConfig(
        batch_size=4, mode="once", shuffle=False, pairs=PairConfig(points=64))))[0]


def test_reference_preset_matches_the_reader_on_the_release(release_tree, release_shards):
    # 137 px images resized at shard time, as the reference resizes them at load time (Pillow's
    # bilinear filter): the same image pixels; clouds to float rounding.
    cfg = PairConfig.reference(points=300)
    b = next(iter(ShardStream(release_shards / "train.json",
                              StreamConfig(batch_size=12, pairs=cfg, mode="once", shuffle=False))))
    items = layout.read_list(release_tree / "train_list2.txt")
    ref = ReferenceTreeDataset(release_tree, items, points=300, image_size=224)
    keys = {(k.model, v): k for k, v in items}
    for j in range(12):
        key = keys[(b["model"][j], int(b["view_partial"][j]))]
        ref_pair = ref.pair(key, int(b["view_partial"][j]), int(b["view_image"][j]))
        assert torch.equal(b["image"][j], ref_pair["image"]), j
        assert torch.allclose(b["partial"][j], ref_pair["partial"], atol=2e-6)
        assert torch.allclose(b["gt"][j], ref_pair["gt"], atol=2e-6)


def test_make_loader_takes_a_batch_size_for_hdf5_only(ours_shards):
    """A stream's batch size has one home, its StreamConfig: make_loader refuses a second one,
    and a map-style dataset must be given one."""
    stream = ShardStream(ours_shards / "train.json", StreamConfig(batch_size=3, pairs=SMALL))
    with pytest.raises(ValueError, match="StreamConfig.batch_size"):
        make_loader(stream, batch_size=3, num_workers=0)
    assert next(iter(make_loader(stream, num_workers=0)))["partial"].shape[0] == 3
    with pytest.raises(ValueError, match="needs a batch_size"):
        make_loader(HDF5Pairs(ours_shards / "train.h5", SMALL), num_workers=0)
