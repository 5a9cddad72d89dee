"""vipcdata.augment: resampling and symmetric mixup on batches and inside the stream."""

import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _reference import naive_farthest_point_indices
from _shards_data import ours_shards, ours_tree  # noqa: F401

from vipcdata.streaming import augment
from vipcdata.streaming.augment import Mixup, Resample
from vipcdata.streaming.stream import ShardStream, StreamConfig
from vipcdata.streaming.pairs import PairConfig


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def sphere(batch=4, n=2048, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(batch, n, 3, generator=g)
    return p / p.norm(dim=-1, keepdim=True)


def dist(a, b):
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")  # exact zeros


def rows_subset(out, src):
    """Every output point of row b is one of the source points of row b."""
    return all(dist(out[b], src[b]).min(1).values.max() == 0 for b in range(len(out)))


@pytest.mark.parametrize("method", ["viewpoint", "halfspace", "mixed"])
@pytest.mark.parametrize("sampling", ["random", "fps"])
def test_resample_shapes_counts_and_seeds(method, sampling):
    pts = sphere(n=512)
    r = Resample(method=method, sampling=sampling, keep=(0.4, 0.7))
    x, pseudo = r(pts, gen(1))
    assert x.shape == pts.shape and x.dtype == pts.dtype
    assert torch.equal(pseudo, pts) and pseudo is not pts
    assert rows_subset(x, pts)
    for b in range(len(pts)):
        distinct = len(torch.unique(x[b], dim=0))
        assert round(0.4 * 512) <= distinct <= round(0.7 * 512)
    again, _ = r(pts, gen(1))
    other, _ = r(pts, gen(2))
    assert torch.equal(x, again) and not torch.equal(x, other)


def test_viewpoint_removal_is_occlusion_like():
    pts = sphere(batch=8)
    x, _ = Resample(method="viewpoint", keep=(0.1, 1.0))(pts, gen(3))
    for b in range(8):
        kept = torch.unique(x[b], dim=0)
        # From outside, a sphere shows one cap: the kept points lie around one direction.
        axis = kept.mean(0) / kept.mean(0).norm()
        assert (kept @ axis).min() > 0.2
        assert 0.2 < len(kept) / 2048 < 0.5


def test_halfspace_removes_one_side():
    pts = sphere(batch=8)
    x, _ = Resample(method="halfspace", keep=(0.5, 0.5))(pts, gen(4))
    for b in range(8):
        kept = torch.unique(x[b], dim=0)
        assert len(kept) == 1024
        # A hemisphere of the unit sphere: its centroid is at distance 1/2 from the centre.
        assert abs(kept.mean(0).norm() - 0.5) < 0.05


def clouds(batch, n):
    """Cloud b lies in x in [b, b + 1): the source of every point is readable."""
    g = torch.Generator().manual_seed(7)
    p = torch.rand(batch, n, 3, generator=g)
    p[..., 0] += torch.arange(batch, dtype=torch.float32)[:, None]
    return p


@pytest.mark.parametrize("sampling", ["random", "fps"])
def test_mixup_counts_images_and_silhouettes(sampling):
    B, N = 6, 300
    g = torch.Generator().manual_seed(8)
    batch = {"partial": clouds(B, N), "gt": clouds(B, 2 * N),
             "image": torch.rand(B, 3, 8, 8, generator=g),
             "silhouette": (torch.rand(B, 1, 8, 8, generator=g) > 0.5).float(),
             "model": [f"m{b}" for b in range(B)]}
    out = Mixup(sampling=sampling)(batch, gen(5))
    lam, partner = out["mix_lambda"].double(), out["mix_partner"]
    assert (partner != torch.arange(B)).all()
    for key, n in (("partial", N), ("gt", 2 * N)):
        assert out[key].shape == batch[key].shape
        src = out[key][..., 0].floor().long()
        for b in range(B):
            own = int((src[b] == b).sum())
            assert own == round(float(lam[b]) * n)
            assert int((src[b] == partner[b]).sum()) == n - own
            assert len(torch.unique(out[key][b], dim=0)) == n  # subsets, no repeats
    w = lam.float()[:, None, None, None]
    assert torch.allclose(out["image"], w * batch["image"] + (1 - w) * batch["image"][partner])
    assert torch.equal(out["silhouette"],
                       torch.maximum(batch["silhouette"], batch["silhouette"][partner]))
    assert out["model"] == batch["model"] and "mix_lambda" not in batch


def test_mixup_lambda_distributions_and_seeds():
    draws = torch.cat([Mixup().draw(64, gen(s))[0] for s in range(20)])
    assert 0.45 < draws.mean() < 0.55 and draws.min() < 0.1 and draws.max() > 0.9  # Beta(1, 1)
    narrow = torch.cat([Mixup(alpha=20.0).draw(64, gen(s))[0] for s in range(20)])
    assert narrow.std() < draws.std() / 2
    ref = torch.cat([Mixup(uniform=(0.4, 0.6)).draw(64, gen(s))[0] for s in range(20)])
    assert ref.min() >= 0.4 and ref.max() <= 0.6
    a, b = Mixup().draw(16, gen(1)), Mixup().draw(16, gen(1))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], Mixup().draw(16, gen(2))[0])


def test_reference_mixup_one_lambda_fps_prefixes_and_one_shuffle():
    """Mixup.reference(): one lambda in [0.4, 0.6] for the batch, partners a permutation, each
    cloud the FPS-from-index-0 prefixes of itself (round(lambda N)) and of its partner (the
    rest), shuffled by one permutation shared by the clouds of equal size."""
    B, N = 5, 120
    batch = {"partial": clouds(B, N), "gt": clouds(B, N) + 0.5, "image": torch.rand(B, 3, 4, 4, generator=gen(2))}
    out = Mixup.reference()(batch, gen(3))
    lam, partner = out["mix_lambda"], out["mix_partner"]
    assert torch.all(lam == lam[0]) and 0.4 <= float(lam[0]) <= 0.6
    assert sorted(partner.tolist()) == list(range(B))
    n_own = round(float(lam.double()[0]) * N)
    for key in ("partial", "gt"):
        for b in range(B):
            own, other = batch[key][b], batch[key][int(partner[b])]
            expect = torch.cat([own[naive_farthest_point_indices(own, n_own)],
                                other[naive_farthest_point_indices(other, N - n_own)]])
            got = out[key][b]
            assert torch.equal(torch.sort(got, dim=0).values, torch.sort(expect, dim=0).values)
    # One shuffle for both clouds: point j of partial and of gt come from the same slot.
    own_partial = out["partial"][..., 0].floor() == torch.arange(B)[:, None]
    own_gt = (out["gt"][..., 0] - 0.5).floor() == torch.arange(B)[:, None]
    assert torch.equal(own_partial | (partner[:, None] == torch.arange(B)[:, None]),
                       own_gt | (partner[:, None] == torch.arange(B)[:, None]))
    assert not torch.equal(own_partial[0], torch.arange(N) < n_own) or partner[0] == 0  # shuffled
    w = lam.float()[:, None, None, None]
    assert torch.allclose(out["image"], w * batch["image"] + (1 - w) * batch["image"][partner])


def test_trainer_callables():
    pts = torch.rand(4, 128, 3)
    x, pseudo = augment.resample(pts, gen())
    assert x.shape == pseudo.shape == (4, 128, 3)
    out = augment.mixup({"partial": x, "gt": pseudo, "image": torch.rand(4, 3, 4, 4)}, gen())
    assert out["partial"].shape == (4, 128, 3) and out["mix_lambda"].shape == (4,)


def test_augmentations_inside_the_stream(ours_shards):
    cfg = StreamConfig(batch_size=4, buffer=8, pairs=PairConfig(points=128, image_size=32),
                       transforms=(augment.resample.batch, augment.mixup))
    stream = ShardStream(ours_shards / "train.json", cfg)
    first = list(stream)
    assert len(first) == 6
    b = first[0]
    assert b["partial"].shape == b["pseudo_gt"].shape == (4, 128, 3)
    assert b["mix_lambda"].shape == (4,) and b["image"].dtype == torch.float32
    stream.set_epoch(0, 2)  # resumed batches carry the same augmentations
    for a, c in zip(first[2:], list(stream)):
        assert torch.equal(a["partial"], c["partial"]) and torch.equal(a["image"], c["image"])
    with pytest.raises(ValueError, match="float32"):
        StreamConfig(transforms=(augment.mixup,), image_dtype="uint8")


def naive_range_image(points, R, t, width, height, focal):
    """The z-buffer as a loop over points, in their order (PCL's RangeImagePlanar rules): a
    point's own pixel takes it if no point hit that pixel yet or if it is nearer; the other
    pixels of its floor/ceil 2 x 2 neighbourhood that no point hit yet keep the smallest range
    offered; then each pixel with a range is back-projected through its centre."""
    cx, cy = width / 2, height / 2
    hit, offered = {}, {}
    for p in points:
        q = R.T @ (p - t)
        if q[2] <= 0:
            continue
        r = float(q.norm())
        xr, yr = cx + focal * float(q[0] / q[2]), cy + focal * float(q[1] / q[2])
        x, y = round(xr), round(yr)
        if not (0 <= x < width and 0 <= y < height):
            continue
        for nx in {math.floor(xr), math.ceil(xr)}:
            for ny in {math.floor(yr), math.ceil(yr)}:
                if (nx, ny) != (x, y) and 0 <= nx < width and 0 <= ny < height and (nx, ny) not in hit:
                    offered[(nx, ny)] = min(offered.get((nx, ny), math.inf), r)
        hit[(x, y)] = min(hit.get((x, y), math.inf), r)
    ranges = {**{k: v for k, v in offered.items() if k not in hit}, **hit}
    front = sum(1 for p in points if (R.T @ (p - t))[2] > 0)
    out = []
    for (x, y), r in ranges.items():
        z = focal * r / math.sqrt((cy - y) ** 2 + (cx - x) ** 2 + focal ** 2)
        out.append(R @ torch.tensor([(x - cx) * z / focal, (y - cy) * z / focal, z], dtype=torch.float64) + t)
    return torch.stack(out), len(hit), front


def test_range_image_resampling_against_a_naive_z_buffer():
    """Small image (occlusions and neighbour fills happen): the vectorised range image equals a
    point-by-point z-buffer; the resampled cloud is made of those points, seeded."""
    g = torch.Generator().manual_seed(4)
    pts = sphere(2, 300, seed=3).double() * 0.6
    res = augment.RangeImageResample(width=40, height=30, focal=25.0, points=256)
    R = augment._rotation_xyz(torch.rand(2, 3, generator=g, dtype=torch.float64) * 6.283)
    t = -R[:, :, 2]
    world, cloud = res.range_image_points(pts, R, t)
    for b in range(2):
        expect, direct, front = naive_range_image(pts[b], R[b], t[b], 40, 30, 25.0)
        got = world[cloud == b]
        assert len(got) == len(expect) and direct < front < len(got)  # points merged in pixels, and fills
        assert torch.allclose(torch.sort(got, 0).values, torch.sort(expect, 0).values, atol=1e-9)
    out, pseudo = res(pts.float(), gen(1))
    assert out.shape == (2, 256, 3) and torch.equal(pseudo, pts.float())
    again, _ = res(pts.float(), gen(1))
    assert torch.equal(out, again) and not torch.equal(out, res(pts.float(), gen(2))[0])
    # At the authors' resolution few points are hidden: the result hugs the partial.
    full, _ = augment.RangeImageResample()(pts.float(), gen(0))
    assert full.shape == (2, 2048, 3) and dist(full[0], pts[0].float()).min(1).values.max() < 5e-3
