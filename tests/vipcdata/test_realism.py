"""vipcdata.streaming.realism: each transform does what it says and leaves the truth alone, and
its uint8 pair path (PairRealism, inside collate_pairs) gives the float batch transform's images
to within uint8 rounding."""

import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from _shards_data import ours_shards, ours_tree  # noqa: E402,F401

from vipcdata.augment import Mixup  # noqa: E402
from vipcdata.loaders import ShardStream, StreamConfig, make_loader  # noqa: E402
from vipcdata.pairs import PairConfig, collate_pairs, expand, to_float  # noqa: E402
from vipcdata.storage.codec import decode_sample  # noqa: E402
from vipcdata.streaming.realism import (  # noqa: E402
    Backgrounds,
    CalibrationError,
    Lighting,
    Occluders,
    PairRealism,
    ThresholdSilhouette,
    realism_transforms,
)
from vipcdata.streaming.segment import read_segment  # noqa: E402
from vipcdata.streaming.shardlist import shards_from_manifest  # noqa: E402

S = 48


def toy_batch(n=4, seed=0):
    """Grey ellipses on black, their silhouettes, and cameras."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(S), torch.arange(S), indexing="ij")
    sil = torch.zeros(n, 1, S, S)
    for b in range(n):
        cy, cx = 24 + 4 * torch.randn(2, generator=g)
        sil[b, 0] = (((yy - cy) / 14) ** 2 + ((xx - cx) / 9) ** 2 <= 1).float()
    image = 0.5 * sil.expand(n, 3, S, S).clone()
    K = torch.tensor([[40.0, 0, 23.5], [0, 40.0, 23.5], [0, 0, 1]]).expand(n, 3, 3).clone()
    return {"image": image, "silhouette": sil, "K": K, "R": torch.eye(3).expand(n, 3, 3).clone(),
            "t": torch.tensor([0.0, 0.0, 2.5]).expand(n, 3).clone()}


def gen(seed=1):
    return torch.Generator().manual_seed(seed)


def test_backgrounds_fill_only_outside_the_silhouette(tmp_path):
    batch = toy_batch()
    inside = batch["silhouette"].expand(-1, 3, -1, -1) > 0
    for kind in ("solid", "texture"):
        out = Backgrounds(kind)(batch, gen())
        assert torch.equal(out["image"][inside], batch["image"][inside])
        assert torch.equal(out["silhouette"], batch["silhouette"])
        outside = out["image"][0][:, ~inside[0, 0]]
        spread = outside.std(dim=1).max()
        assert (spread == 0) if kind == "solid" else (spread > 0.05), kind
    for colour in ((0, 0, 255), (0, 255, 0)):  # BGR: red and green images
        cv2.imwrite(str(tmp_path / f"{colour[1]}.png"), np.full((30, 40, 3), colour, np.uint8))
    out = Backgrounds("images", str(tmp_path))(batch, gen())
    for b in range(4):  # each sample's background is one of the two images
        outside = out["image"][b][:, ~inside[b, 0]]
        red, green = outside[0], outside[1]
        assert torch.all((red == 1) & (green == 0)) or torch.all((red == 0) & (green == 1))
    assert torch.equal(Backgrounds("texture", p=0.0)(batch, gen())["image"], batch["image"])
    with pytest.raises(ValueError, match="not a folder"):
        Backgrounds("images", str(tmp_path / "nope"))


def test_lighting_scales_the_object_and_its_rim_by_a_gain_and_a_linear_ramp():
    batch = toy_batch()
    sil = batch["silhouette"][:, 0] > 0
    rim = ~sil & (F.max_pool2d(sil[:, None].float(), 3, 1, 1)[:, 0] > 0)  # just outside
    batch["image"][:, :, rim[0]] = 0.2  # an antialiased edge: some of the object's colour
    lit = sil | rim
    assert torch.equal(Lighting((1, 1), (1, 1), 0.0)(batch, gen())["image"], batch["image"])
    out = Lighting(gain=(0.8, 1.2), colour=(1, 1), ramp=0.3)(batch, gen())
    assert torch.equal(out["image"][:, :, ~lit[0]][0], batch["image"][:, :, ~lit[0]][0])  # black
    ratio = out["image"][0, 0][lit[0]] / batch["image"][0, 0][lit[0]]
    ys, xs = torch.nonzero(lit[0], as_tuple=True)
    A = torch.stack([torch.ones_like(xs), xs, ys], 1).double()
    coef, *_ = np.linalg.lstsq(A.numpy(), ratio.double().numpy(), rcond=None)
    resid = ratio.double().numpy() - A.numpy() @ coef
    assert np.abs(resid).max() < 1e-5  # gain x (1 + linear ramp): a plane in (x, y)
    slope = math.hypot(coef[1], coef[2]) * (S - 1) / 2  # per half image
    assert 0 < slope <= 1.2 * 0.3 / math.sqrt(2) + 1e-6


def test_occluders_cover_the_drawn_fraction_and_keep_the_silhouette():
    batch = toy_batch(6)
    out = Occluders(fraction=(0.2, 0.4))(batch, gen())
    assert torch.equal(out["silhouette"], batch["silhouette"])
    assert ((out["occluded"] >= 0.2 - 0.02) & (out["occluded"] <= 0.4 + 0.02)).all()
    for b in range(6):
        inside = batch["silhouette"][b, 0] > 0
        changed = (out["image"][b] != batch["image"][b]).any(0)
        assert (changed & inside).sum() / inside.sum() <= out["occluded"][b] + 1e-6


def numpy_occluder(sil, box, fraction, centre, aspect, rect):
    """The occluder's shape by whole-array numpy (the compiled kernel's reference): the
    silhouette pixels' reach in the shape's metric, its exact quantile, the mask."""
    x0, y0, w, h = box
    ys, xs = np.nonzero(sil[y0:y0 + h, x0:x0 + w])
    cx, cy = int(xs[centre]), int(ys[centre])
    metric = np.array([aspect, 1 / aspect], np.float32)

    def reach(dx, dy):
        return np.maximum(np.abs(dx), np.abs(dy)) if rect else dx * dx + dy * dy

    d = np.stack([xs - cx, ys - cy]).astype(np.float32) * metric[:, None]
    need = max(1, math.ceil(fraction * len(xs)))
    r = np.sort(reach(d[0], d[1]))[need - 1]
    half = (math.sqrt(r) if not rect else float(r)) / metric + 1
    size = sil.shape[0]
    cols = slice(max(0, x0 + cx - int(half[0])), min(size, x0 + cx + int(half[0]) + 1))
    rows = slice(max(0, y0 + cy - int(half[1])), min(size, y0 + cy + int(half[1]) + 1))
    dx = (np.arange(cols.start, cols.stop) - (x0 + cx)).astype(np.float32) * metric[0]
    dy = (np.arange(rows.start, rows.stop) - (y0 + cy)).astype(np.float32) * metric[1]
    mask = reach(dx, dy[:, None]) <= r
    return rows, cols, mask, np.count_nonzero(mask & (sil[rows, cols] > 0)) / len(xs)


def test_occluder_shape_equals_the_numpy_reference():
    from vipcdata.streaming.realism.occluders import _occluder

    rng = np.random.default_rng(3)
    for trial in range(40):
        sil = np.zeros((64, 64), np.uint8)
        for _ in range(3):  # blobs, some touching the border
            cy, cx, ry, rx = rng.integers(0, 64, 2).tolist() + rng.integers(3, 20, 2).tolist()
            yy, xx = np.ogrid[:64, :64]
            sil[((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1] = 1
        box = cv2.boundingRect(sil)
        args = (float(rng.uniform(0.01, 0.9)), int(rng.integers(np.count_nonzero(sil))),
                float(rng.uniform(0.5, 2.0)), bool(trial % 2))
        rows, cols, mask, covered = _occluder(sil, box, *args)
        ref = numpy_occluder(sil, box, *args)
        assert (rows, cols, covered) == ref[:2] + (ref[3],)
        assert mask.dtype == bool and np.array_equal(mask, ref[2])
        assert covered >= args[0]  # the quantile: at least the drawn share


def test_calibration_error_perturbs_cameras_by_the_stated_sigmas():
    batch = toy_batch(2000)
    same = CalibrationError(0, 0, 0, 0)(batch, gen())
    for k in ("K", "R", "t"):
        assert torch.allclose(same[k], batch[k], atol=1e-6)
    out = CalibrationError(focal_sigma=0.02, principal_sigma_px=2.0, rotation_sigma_deg=1.0,
                           translation_sigma=0.02)(batch, gen())
    R = out["R"]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand_as(R), atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(2000), atol=1e-5)
    focal = out["K"][:, 0, 0] / 40.0 - 1
    assert focal.std() == pytest.approx(0.02, rel=0.1)
    assert (out["K"][:, 0, 2] - 23.5).std() == pytest.approx(2.0, rel=0.1)
    angle = torch.rad2deg(torch.acos(((R.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)))
    assert angle.mean() == pytest.approx(1.0 * math.sqrt(2 / math.pi), rel=0.1)  # |N(0, 1 deg)|
    assert (out["t"] - batch["t"]).std() == pytest.approx(0.02, rel=0.1)
    assert torch.equal(out["image"], batch["image"])


def test_threshold_silhouette_breaks_once_backgrounds_are_on():
    batch = toy_batch()
    assert torch.equal(ThresholdSilhouette()(batch, gen())["silhouette"], batch["silhouette"])
    textured = Backgrounds("texture")(batch, gen())
    assert ThresholdSilhouette()(textured, gen())["silhouette"].mean() > 0.95


def test_realism_names_and_the_stream(ours_shards):  # noqa: F811
    assert [type(t).__name__ for t in realism_transforms("all")] == \
        ["Lighting", "Backgrounds", "Occluders", "CalibrationError"]
    assert realism_transforms("none") == ()
    with pytest.raises(ValueError, match="unknown realism"):
        realism_transforms("fog")
    pairs = PairConfig(points=256)
    clean = next(iter(ShardStream(ours_shards / "train.json", StreamConfig(
        batch_size=4, mode="once", shuffle=False, pairs=pairs))))
    cfg = StreamConfig(batch_size=4, mode="once", shuffle=False, pairs=pairs,
                       transforms=realism_transforms("all"))
    a = next(iter(ShardStream(ours_shards / "train.json", cfg)))
    b = next(iter(ShardStream(ours_shards / "train.json", cfg)))
    assert torch.equal(a["image"], b["image"])  # seeded by the stream
    assert not torch.equal(a["image"], clean["image"])
    assert torch.equal(a["silhouette"], clean["silhouette"]) and torch.equal(a["gt"], clean["gt"])
    assert not torch.equal(a["K"], clean["K"])


def shard_pairs(manifest, cfg, count=8):
    """The first ``count`` pairs of a split, as make_pair gives them (stored crops, bits)."""
    pairs = []
    for info in shards_from_manifest(manifest):
        for raw in read_segment(info):
            pairs += [spec.make() for spec in expand(decode_sample(raw, info.url), cfg, seed=3)]
            if len(pairs) >= count:
                return pairs[:count]
    return pairs


def levels(image):
    """float images -> their uint8 levels, clipped as uint8 clips."""
    return (image.clamp(0, 1) * 255).round().to(torch.int16)


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pool")
    rng = np.random.default_rng(0)
    for k, shape in enumerate(((30, 40, 3), (26, 26, 3))):  # smooth once enlarged by 10
        coarse = rng.integers(0, 256, shape, dtype=np.uint8)
        cv2.imwrite(str(folder / f"{k}.png"), np.kron(coarse, np.ones((10, 10, 1), np.uint8)))
    return str(folder)


@pytest.mark.parametrize("name", ["lighting", "solid", "texture", "images", "occluders",
                                  "calibration", "threshold", "all", "on white"])
def test_the_pair_path_is_the_float_transforms_in_uint8(ours_shards, pool, name):  # noqa: F811
    # "on white": composited on white, the image is not 0 around the object's crop
    cfg = PairConfig(points=64, image_size=64,  # the stored size: its crops, as a stream
                     background="white" if name == "on white" else "black")
    pairs = shard_pairs(ours_shards / "train.json", cfg)
    transforms = {
        "lighting": (Lighting(),), "solid": (Backgrounds("solid", p=0.7),),
        "texture": (Backgrounds("texture"),), "images": (Backgrounds("images", pool),),
        "occluders": (Occluders(),), "calibration": (CalibrationError(),),
        "threshold": (Lighting(), ThresholdSilhouette(0.1)),
        "all": realism_transforms("all", pool) + (ThresholdSilhouette(),),
        "on white": (Lighting(), Backgrounds("texture"))}[name]
    clean = collate_pairs(pairs, cfg)
    ref, g = clean, gen(5)
    for t in transforms:
        ref = t(ref, g)
    fast = collate_pairs(pairs, cfg, realism=PairRealism(transforms, gen(5)))
    diff = (levels(fast["image"]) - levels(ref["image"])).abs()
    assert diff.max() <= 1, name
    assert (diff == 0).float().mean() > 0.9, name  # off by one at rounding ties
    if name != "calibration":
        assert not torch.equal(fast["image"], clean["image"]), name
    for k in ("K", "R", "t", "gt", "partial"):
        assert torch.equal(fast[k], ref[k]), (name, k)
    if "occluded" in ref:
        assert torch.equal(fast["occluded"], ref["occluded"]), name
        assert (fast["occluded"] > 0).all()
    if any(isinstance(t, ThresholdSilhouette) for t in transforms):
        # The fast image's own threshold; near the threshold rounding can flip a pixel.
        level = 26 if name == "threshold" else 1
        assert torch.equal(fast["silhouette"][:, 0] > 0,
                           levels(fast["image"]).amax(1) >= level)
        assert (fast["silhouette"] == ref["silhouette"]).float().mean() > 0.99
    else:
        assert torch.equal(fast["silhouette"], clean["silhouette"]), name
    # uint8 transport: the same batch once converted
    sent = to_float(collate_pairs(pairs, cfg, "uint8",
                                  realism=PairRealism(transforms, gen(5))))
    for k, v in fast.items():
        assert torch.equal(sent[k], v) if isinstance(v, torch.Tensor) else sent[k] == v, k


def test_no_background_on_silhouette_pixels_outside_the_crop(ours_shards):  # noqa: F811
    """A silhouette pixel where the stored crop is black (outside its box) is the object's: no
    background there (the one-pass composition covers only the crop, so such pairs take the
    transform-by-transform path)."""
    cfg = PairConfig(points=64, image_size=64)
    pairs = shard_pairs(ours_shards / "train.json", cfg, count=4)
    q = pairs[0]
    (y0, x0), (h, w) = q["image_at"], q["image"].shape[1:]
    free = np.ones((64, 64), bool)
    free[y0:y0 + h, x0:x0 + w] = False
    y, x = np.argwhere(free)[0]
    sil = np.unpackbits(q["silhouette_bits"], axis=-1, count=64)
    sil[y, x] = 1
    q["silhouette_bits"] = np.packbits(sil, axis=-1)
    transforms = (Lighting(), Backgrounds("texture"))
    ref, g = collate_pairs(pairs, cfg), gen(5)
    for t in transforms:
        ref = t(ref, g)
    fast = collate_pairs(pairs, cfg, realism=PairRealism(transforms, gen(5)))
    assert (fast["image"][0, :, y, x] == 0).all()
    outside = fast["image"][0, :, ~torch.from_numpy(sil.astype(bool))]
    assert (outside > 0).any(0).float().mean() > 0.9  # the background is on
    assert (levels(fast["image"]) - levels(ref["image"])).abs().max() <= 1


def test_photograph_crops_resize_as_cv2_resize(pool):
    """The warp of a crop is cv2.resize's bilinear resize of it (flipped when drawn so), to
    within its 1/32 pixel positions; shrinking past 1.5x takes the area filter. (No larger
    cv2.resize here: from ~400 px it starts the thread pool, and later forks would hang.)"""
    photos = Backgrounds("images", pool)
    image = photos._pool[0].transpose(1, 2, 0)  # (H, W, 3)
    for y, x, side, flip, size in ((0, 0, 130, False, 224), (3, 40, 200, True, 224),
                                   (0, 0, 256, True, 224), (10, 17, 224, False, 224),
                                   (1, 2, 250, True, 300)):  # 300 px: in bands
        out = np.empty((3, size, size), np.uint8)
        photos._crop((0, y, x, side, flip), size, out)
        patch = image[y:y + side, x:x + side]
        ref = cv2.resize(np.ascontiguousarray(patch[:, ::-1] if flip else patch), (size, size),
                         interpolation=cv2.INTER_LINEAR).transpose(2, 0, 1)
        diff = np.abs(out.astype(int) - ref)
        assert diff.max() <= 1 and diff.mean() < 0.2, (side, flip)
    small = np.empty((3, 64, 64), np.uint8)
    photos._crop((0, 5, 6, 200, True), 64, small)
    ref = cv2.resize(np.ascontiguousarray(image[5:205, 6:206][:, ::-1]), (64, 64),
                     interpolation=cv2.INTER_AREA)
    assert np.array_equal(small, ref.transpose(2, 0, 1))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
def test_the_pair_path_starts_no_thread(ours_shards, pool):  # noqa: F811
    """No OpenCV thread pool in the process that runs it: DataLoader workers forked after one
    hang (in cv2.setNumThreads)."""
    code = f"""if True:
        import os, sys, numpy as np, torch
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_realism import shard_pairs
        from vipcdata.pairs import PairConfig, collate_pairs
        from vipcdata.streaming.realism import PairRealism, ThresholdSilhouette, realism_transforms
        cfg = PairConfig(points=64)
        pairs = shard_pairs({str(ours_shards / "train.json")!r}, cfg)
        before = len(os.listdir("/proc/self/task"))
        for ts in (realism_transforms("all", {pool!r}) + (ThresholdSilhouette(),),
                   realism_transforms("lighting,solid,occluders")):
            collate_pairs(pairs, cfg, "uint8", realism=PairRealism(ts, torch.Generator()))
        photos = realism_transforms("backgrounds", {pool!r})[0]
        for side in (130, 256):  # 224 px crops, bilinear (the test pairs' images are smaller)
            photos._crop((0, 0, 0, side, True), 224, np.empty((3, 224, 224), np.uint8))
        photos._crop((0, 0, 0, 250, False), 400, np.empty((3, 400, 400), np.uint8))  # banded
        print(len(os.listdir("/proc/self/task")) - before)
    """
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0"


def test_realism_streams_send_uint8(ours_shards):  # noqa: F811
    pairs = PairConfig(points=256)
    cfg = StreamConfig(batch_size=4, mode="once", shuffle=False, pairs=pairs,
                       transforms=realism_transforms("all"))
    a = next(iter(ShardStream(ours_shards / "train.json", cfg)))
    sent = next(iter(ShardStream(ours_shards / "train.json",
                                 StreamConfig(**{**vars(cfg), "image_dtype": "uint8"}))))
    assert sent["image"].dtype == torch.uint8 and "silhouette_bits" in sent
    for k, v in to_float(sent).items():
        assert torch.equal(v, a[k]) if isinstance(v, torch.Tensor) else v == a[k], k
    loaded = next(iter(make_loader(ShardStream(ours_shards / "train.json", cfg), num_workers=1)))
    assert torch.equal(loaded["image"], a["image"]) and torch.equal(loaded["K"], a["K"])
    assert make_loader(ShardStream(ours_shards / "train.json", cfg),
                       num_workers=0).loader.dataset.config.image_dtype == "uint8"
    with pytest.raises(ValueError, match="other than image realism"):
        StreamConfig(image_dtype="uint8", transforms=(Mixup(),))
    assert not PairRealism.handles(realism_transforms("lighting") + (Mixup(),))


def test_leading_realism_runs_in_collation_and_the_rest_after(ours_shards,  # noqa: F811
                                                               monkeypatch):
    cfg = StreamConfig(batch_size=4, mode="once", shuffle=False, pairs=PairConfig(points=256),
                       transforms=realism_transforms("lighting,backgrounds,occluders") +
                       (Mixup(), CalibrationError()))
    assert PairRealism.leading(cfg.transforms) == 3
    fast = next(iter(ShardStream(ours_shards / "train.json", cfg)))
    monkeypatch.setattr(PairRealism, "leading", staticmethod(lambda transforms: 0))
    ref = next(iter(ShardStream(ours_shards / "train.json", cfg)))  # all as batch transforms
    assert (levels(fast["image"]) - levels(ref["image"])).abs().max() <= 1
    assert not torch.equal(fast["image"], ref["image"])  # the pair path's own rounding
    for k in ("partial", "gt", "mix_lambda", "mix_partner", "occluded", "K"):
        assert torch.equal(fast[k], ref[k]), k
