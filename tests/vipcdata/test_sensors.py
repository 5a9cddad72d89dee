"""vipcdata.sensors: each error of the depth-sensor model against its closed form on planes,
the subset-first partial against measuring every pixel, and the loader's sensor against
generation's."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from vipcdata import layout
from vipcdata.cameras import backproject
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.images import decode_depth, encode_depth
from vipcdata.sensors import (
    PRESETS,
    SensorModel,
    incidence_deg,
    sensor_model,
    sensor_partial,
)

K = np.array([[200.0, 0.0, 99.5], [0.0, 200.0, 99.5], [0.0, 0.0, 1.0]])
SIZE = 200


def plane_depth(z0: float, tilt_deg: float = 0.0) -> np.ndarray:
    """Depth map of a plane through (0, 0, z0) turned by ``tilt_deg`` about the camera's y axis
    (0: facing the camera), covering the whole image."""
    u = np.arange(SIZE)[None, :].repeat(SIZE, 0)
    x_over_z = (u - K[0, 2]) / K[0, 0]
    t = math.tan(math.radians(tilt_deg))
    return z0 / (1.0 - t * x_over_z)  # z = z0 + t x on the plane, x = z x_over_z


def test_no_errors_is_back_projection():
    depth = plane_depth(2.0, 30.0)
    depth[:20] = 0.0
    got = SensorModel().apply(depth, K, np.random.default_rng(0))
    np.testing.assert_allclose(got, backproject(depth, K), rtol=0, atol=1e-12)


def test_axial_noise_has_the_stated_sigma():
    model = SensorModel(axial_a_m=0.0012, axial_b_per_m=0.0019, axial_z0_m=0.4,
                        stereo_subpixel_px=0.08, stereo_focal_px=424, stereo_baseline_m=0.05)
    depth = plane_depth(2.0)  # 1 m at 0.5 m per unit
    pts = model.apply(depth, K, np.random.default_rng(1))
    z_m = 1.0
    sigma_m = 0.0012 + 0.0019 * (z_m - 0.4) ** 2 + z_m ** 2 * 0.08 / (424 * 0.05)
    resid = pts[:, 2] - 2.0
    assert len(pts) == depth.size
    assert resid.std() == pytest.approx(sigma_m / 0.5, rel=0.03)
    assert abs(resid.mean()) < 4 * resid.std() / math.sqrt(len(resid))
    # x and y scale with the noisy z along the same ray: the pixel does not move.
    np.testing.assert_allclose(pts[:, :2] / pts[:, 2:], backproject(depth, K)[:, :2] / 2.0,
                               atol=1e-12)


def test_disparity_quantisation_gives_the_sensor_depth_levels():
    model = SensorModel(stereo_focal_px=580, stereo_baseline_m=0.075, disparity_step_px=1 / 8)
    depth = plane_depth(2.0, 40.0)
    pts = model.apply(depth, K, np.random.default_rng(0))
    disparity = 580 * 0.075 / (pts[:, 2] * 0.5)
    steps = disparity * 8
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    assert np.abs(pts[:, 2] - backproject(depth, K)[:, 2]).max() <= \
        0.5 / 8 * (depth.max() * 0.5) ** 2 / (580 * 0.075) / 0.5 * 1.01  # half a step


def test_grazing_dropout_follows_the_incidence_ramp():
    """On tilted planes the kept fraction is the mean of 1 - ramp(exact incidence angle) over
    the pixels, and the estimated angle at the centre is the tilt."""
    model = SensorModel(grazing_deg=(70.0, 85.0))
    rng = np.random.default_rng(2)
    inner = (slice(2, -2), slice(2, -2))
    vv, uu = np.mgrid[0:SIZE, 0:SIZE]
    ray = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones(uu.shape)], -1)
    for tilt in (0.0, 50.0, 70.0, 80.0):
        depth = np.zeros((SIZE, SIZE))
        depth[inner] = plane_depth(2.0, tilt)[inner]
        normal = np.array([-math.tan(math.radians(tilt)), 0.0, 1.0])  # of z = z0 + tan(t) x
        cos = np.abs(ray @ normal) / (np.linalg.norm(ray, axis=-1) * np.linalg.norm(normal))
        exact = np.degrees(np.arccos(cos))
        hit = depth > 0  # a steep plane passes behind the camera on one side
        pad = np.pad(hit, 1)
        whole = pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
        exact[~whole] = 0.0  # a missing neighbour: no normal, left to the edge terms
        expect = np.mean(1 - np.clip((exact[hit] - 70.0) / 15.0, 0, 1))
        kept = len(model.apply(depth, K, rng)) / np.count_nonzero(depth > 0)
        assert kept == pytest.approx(expect, abs=0.01), tilt
        rows, cols = np.nonzero(hit)
        padded = np.pad(depth, 1)
        near = np.stack([padded[rows, cols + 1], padded[rows + 2, cols + 1],
                         padded[rows + 1, cols], padded[rows + 1, cols + 2]])
        angles = np.zeros((SIZE, SIZE))
        angles[hit] = incidence_deg(depth[hit], near, rows, cols, K)
        assert angles[100, 100] == pytest.approx(exact[100, 100], abs=0.2)
        assert angles[100, 100] == pytest.approx(tilt, abs=0.5)
    assert expect < 0.7  # the 80 degree plane loses a good part of its pixels


def test_edges_drop_and_fly_only_at_discontinuities_and_silhouettes():
    depth = np.zeros((SIZE, SIZE))
    depth[40:160, 40:100] = 2.0
    depth[40:160, 100:160] = 2.4  # a step of 0.2 m at 0.5 m per unit
    model = SensorModel(edge_jump_m=0.05, edge_dropout=1.0)
    kept = model.apply(depth, K, np.random.default_rng(0))
    uv = np.round(kept[:, :2] / kept[:, 2:] * 200 + 99.5).astype(int)
    cols, rows = uv[:, 0], uv[:, 1]
    assert not np.isin(cols, [40, 99, 100, 159]).any() and not np.isin(rows, [40, 159]).any()
    assert len(kept) == 118 * 116  # every other pixel stays
    fly = SensorModel(flying_fraction=1.0, flying_extent_m=0.05)
    pts = fly.apply(depth, K, np.random.default_rng(0))
    moved = pts[:, 2] - backproject(depth, K)[:, 2]
    silhouette = np.zeros_like(depth, bool)
    silhouette[40:160, 40:160] = True
    silhouette[41:159, 41:159] = False
    on_edge = silhouette[depth > 0]
    assert (moved[~on_edge] == 0).all() and (moved[on_edge] > 0).all()
    assert moved.max() <= 0.05 / 0.5  # at most the extent, in object units


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_give_flying_pixels_at_silhouettes_with_grazing_dropout_on(name):
    """Every preset has grazing dropout and flying pixels: silhouette pixels (no normal) must
    reach the flying-pixel stage, so some measurements land far behind their surface."""
    model = dataclasses.replace(PRESETS[name], axial_a_m=0.0, axial_b_per_m=0.0,
                                stereo_subpixel_px=0.0, disparity_step_px=0.0, lateral_sigma_px=0.0)
    depth = np.zeros((SIZE, SIZE))
    depth[40:160, 40:160] = 2.0
    pts = model.apply(depth, K, np.random.default_rng(0))
    behind = pts[:, 2] - 2.0
    silhouette = 4 * 119  # pixels on the square's border
    flying = np.count_nonzero(behind > 1e-6)
    expect = silhouette * (1 - model.edge_dropout) * model.flying_fraction
    assert flying == pytest.approx(expect, rel=0.25)
    assert behind.max() <= model.flying_extent_m / model.metres_per_unit + 1e-9


def test_lateral_jitter_moves_pixels_by_sigma():
    model = SensorModel(lateral_sigma_px=0.8)
    depth = plane_depth(2.0)
    pts = model.apply(depth, K, np.random.default_rng(3))
    u = pts[:, 0] / pts[:, 2] * 200 + 99.5
    grid = np.nonzero(depth > 0)[1]
    assert (u - grid).std() == pytest.approx(0.8, rel=0.03)


def test_presets_custom_files_and_bad_specs(tmp_path):
    assert sensor_model("none") is None and sensor_model("kinect-like") is PRESETS["kinect-like"]
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"lateral_sigma_px": 1.5, "grazing_deg": [60, 80]}))
    mine = sensor_model(str(path))
    assert mine.lateral_sigma_px == 1.5 and mine.grazing_deg == (60, 80)
    assert SensorModel.from_json(mine.to_json()) == mine
    path.write_text(json.dumps({"lateral_sigmaa": 1}))
    with pytest.raises(ValueError, match="mine.json: not a sensor model.*lateral_sigmaa"):
        sensor_model(str(path))
    with pytest.raises(ValueError, match="--sensor must be one of"):
        sensor_model("kinect")
    with pytest.raises(ValueError, match="edge_dropout"):
        SensorModel(edge_dropout=2)


def test_generation_with_a_sensor_is_seeded_and_leaves_the_rest_alone(tmp_path):
    tasks = procedural_tasks([("chair", 1)], 0)
    base = dict(views=2, size=96, points=512, partial_method="depth")
    runs = {}
    for name, sensor in (("clean", None), ("a", PRESETS["kinect-like"]),
                         ("b", PRESETS["kinect-like"])):
        generate(tasks, tmp_path / name, GenerateConfig(**base, sensor=sensor), progress=False,
                 log=lambda m: None)
        key = layout.complete_objects(tmp_path / name)[0]
        runs[name] = [(layout.read_dat(layout.partial_path(tmp_path / name, key, v)),
                       layout.read_dat(layout.gt_path(tmp_path / name, key, v))) for v in (0, 1)]
    for v in (0, 1):
        assert np.array_equal(runs["a"][v][0], runs["b"][v][0])  # seeded per object and view
        assert not np.array_equal(runs["a"][v][0], runs["clean"][v][0])
        assert np.array_equal(runs["a"][v][1], runs["clean"][v][1])  # the GT is untouched
    with pytest.raises(ValueError, match="--partial-method depth"):
        GenerateConfig(sensor=PRESETS["kinect-like"])
    cfg = json.loads((tmp_path / "a" / "generate.json").read_text())["config"]
    assert cfg["sensor"]["name"] == "kinect-like"
    assert "sensor" not in json.loads((tmp_path / "clean" / "generate.json").read_text())["config"]


def reference_partial(model: SensorModel, depth: np.ndarray, count: int, rng) -> np.ndarray:
    """Brute force: every pixel measured on whole images, stage by stage as the model defines
    them, then a random ``count``-subset of the measurements (or all plus repeats). (M, 3)
    camera points; lateral jitter and quantisation are not modelled (the tests turn them off)."""
    hit = depth > 0
    pad = np.pad(depth, 1)
    near = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    silhouette = hit & (near <= 0).any(axis=0)
    jump = (near > 0) & (np.abs(near - depth) > model.edge_jump_m / model.metres_per_unit)
    edge = silhouette | (hit & jump.any(axis=0))
    rows, cols = np.nonzero(hit)
    angle = np.zeros(depth.shape)  # silhouette pixels: no normal, only the edge terms
    inner = hit & ~silhouette
    angle[inner] = incidence_deg(depth[inner], near[:, inner], *np.nonzero(inner), K)
    lo, hi = model.grazing_deg
    keep = rng.random(depth.shape) >= (np.clip((angle - lo) / (hi - lo), 0, 1) if lo < 90 else 0)
    keep &= ~(edge & (rng.random(depth.shape) < model.edge_dropout))
    z = depth * model.metres_per_unit
    z = z + (silhouette & (rng.random(depth.shape) < model.flying_fraction)) * rng.uniform(
        0, model.flying_extent_m, depth.shape)
    sigma = model.axial_a_m + model.axial_b_per_m * (z - model.axial_z0_m) ** 2
    z = (z + rng.normal(0, 1, depth.shape) * sigma) / model.metres_per_unit
    keep &= hit
    pts = backproject(np.where(keep, z, 0.0), K)
    if len(pts) >= count:
        return pts[rng.choice(len(pts), count, replace=False)]
    return np.concatenate([pts, pts[rng.integers(0, len(pts), count - len(pts))]])


def _classes(pts: np.ndarray, depth: np.ndarray, labels: np.ndarray):
    """Each point's pixel class (``labels`` of the pixel it was measured at) and its depth
    error (object units); the ray through the pixel is kept by every error modelled here."""
    cols = np.round(pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2]).astype(int)
    rows = np.round(pts[:, 1] / pts[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    return labels[rows, cols], pts[:, 2] - depth[rows, cols]


def test_measuring_only_the_needed_pixels_has_the_statistics_of_measuring_all():
    """sensor_partial measures ~count pixels in a random order; its partials must be
    distributed like the brute-force reference's: the same shares of silhouette-edge, step-edge,
    grazing and interior points, the same axial noise and flying pixels, and, when the view
    has fewer measurements than points, the same number of distinct ones."""
    noise = dict(axial_a_m=0.002, axial_b_per_m=0.004, axial_z0_m=0.4)
    edges = SensorModel(**noise, edge_jump_m=0.05, edge_dropout=0.6, flying_fraction=0.4,
                        flying_extent_m=0.05)
    grazing = SensorModel(**noise, grazing_deg=(60.0, 80.0))
    depth = np.zeros((SIZE, SIZE))
    depth[30:170, 30:100] = plane_depth(2.0)[30:170, 30:100]
    depth[30:170, 100:170] = plane_depth(2.6, -75.0)[30:170, 100:170]  # steep: grazing dropout
    pad = np.pad(depth, 1)
    near = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    labels = np.zeros(depth.shape, int)  # 0 flat interior, 1 steep interior, 2 step, 3 outline
    labels[:, 100:] = 1
    labels[(np.abs(near - depth) > 0.1).any(axis=0)] = 2
    labels[(depth > 0) & (near <= 0).any(axis=0)] = 3
    near_, far_ = 1.0, 4.0
    code = encode_depth(depth, near_, far_)
    stored = decode_depth(code, near_, far_).astype(np.float64)
    R, t = np.eye(3), np.zeros(3)
    for model in (edges, grazing):
        stats = {"subset-first": [], "all pixels": []}
        for seed in range(10):
            for name in stats:
                if name == "subset-first":
                    pts, distinct = sensor_partial(model, code, near_, far_, K, R, t, 3000, seed)
                    assert distinct == 3000 and pts.shape == (3000, 3)
                else:
                    pts = reference_partial(model, stored, 3000, np.random.default_rng(seed))
                cls, err = _classes(pts, stored, labels)
                flat = err[cls == 0]
                flying = (err[cls == 3] > 0.02).mean() if model is edges else 0.0
                stats[name].append([*(np.bincount(cls, minlength=4) / len(cls)),
                                    flat[np.abs(flat) < 0.02].std(), flying])
        a, b = (np.array(stats[k]) for k in stats)
        se = np.sqrt(a.var(0) / len(a) + b.var(0) / len(b))
        assert (np.abs(a.mean(0) - b.mean(0)) < 4 * se + 1e-4).all(), (a.mean(0), b.mean(0), se)
        sigma = (0.002 + 0.004 * (1.0 - 0.4) ** 2) / 0.5  # at z = 2 units = 1 m
        assert a.mean(0)[4] == pytest.approx(sigma, rel=0.05)
        if model is edges:  # edges thinned, not gone; some flying
            assert 0.003 < b.mean(0)[2] < 0.01 and 0.005 < b.mean(0)[3] < 0.02
            assert b.mean(0)[5] > 0.2
        else:  # the steep half thinned
            # the outline has no normal and this model no edge terms: it stays
            assert 0.2 < b.mean(0)[1] < 0.45 and b.mean(0)[3] > 0.005, b.mean(0)
    # More points than the view yields: every pixel measured, the survivors all distinct.
    few = depth.copy()
    few[:, 60:] = 0.0
    code = encode_depth(few, near_, far_)
    kept = [sensor_partial(edges, code, near_, far_, K, R, t, 10 ** 4, s)[1] for s in range(8)]
    ref = [len(np.unique(reference_partial(edges, decode_depth(code, near_, far_).astype(
        np.float64), 10 ** 4, np.random.default_rng(s)), axis=0)) for s in range(8)]
    assert abs(np.mean(kept) - np.mean(ref)) < 4 * np.sqrt((np.var(kept) + np.var(ref)) / 8) + 2
    assert max(kept) < np.count_nonzero(few) < 10 ** 4


def test_sensor_partial_is_seeded_exact_in_count_and_the_same_from_a_crop():
    model = PRESETS["kinect-like"]
    depth = np.zeros((SIZE, SIZE))
    depth[50:120, 40:150] = plane_depth(2.0, 40.0)[50:120, 40:150]
    code = encode_depth(depth, 1.0, 3.0)
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    t = np.array([0.1, -0.2, 2.0])
    args = (model, code, 1.0, 3.0, K, R, t, 2048)
    pts, distinct = sensor_partial(*args, 7)
    again, _ = sensor_partial(*args, 7)
    crop, _ = sensor_partial(model, code[45:125, 35:155], 1.0, 3.0, K, R, t, 2048, 7,
                             at=(45, 35))
    assert pts.shape == (2048, 3) and distinct == 2048
    assert np.array_equal(pts, again) and np.array_equal(pts, crop)
    assert not np.array_equal(pts, sensor_partial(*args, 8)[0])
    cam = pts @ R.T + t  # world -> camera: the points lie on the plane, up to the noise
    assert np.abs(cam[:, 2] - 2.0 / (1 - math.tan(math.radians(40)) * cam[:, 0] / cam[:, 2])
                  ).max() < 0.1
    small = np.zeros_like(code)
    small[100:103, 100:103] = code[100, 100]
    many, distinct = sensor_partial(model, small, 1.0, 3.0, K, R, t, 50, 0)
    assert many.shape == (50, 3) and distinct <= 9
    assert len(np.unique(many, axis=0)) == distinct  # the rest are repeats
    with pytest.raises(ValueError, match="empty"):
        sensor_partial(model, np.zeros_like(code), 1.0, 3.0, K, R, t, 50, 0)


@pytest.fixture(scope="module")
def sensor_trees(tmp_path_factory):
    """The same objects generated clean (depth-map partials) and with the kinect-like sensor,
    the clean tree sharded with depth maps, the sensor tree without."""
    from vipcdata.storage.shards import ShardConfig, shard_tree

    root = tmp_path_factory.mktemp("sensor_trees")
    tasks = procedural_tasks([("chair", 2), ("airplane", 1)], 3)
    base = dict(views=4, size=80, points=384, partial_method="depth", seed=5)
    for name, sensor in (("clean", None), ("kinect", PRESETS["kinect-like"])):
        generate(tasks, root / name, GenerateConfig(**base, sensor=sensor), progress=False,
                 log=lambda m: None)
        shard_tree(root / name, root / f"{name}-shards",
                   ShardConfig(formats=("webdataset", "hdf5"), depth=name == "clean"),
                   progress=False, log=lambda m: None)
    return root


def test_the_loader_sensor_on_clean_depth_shards_gives_the_generated_sensor_partials(
        sensor_trees):
    """PairConfig.sensor with the generation's noise reproduces `vipc generate --sensor`:
    every view's partial equals the stored one, and whole batches (random pairing, resampled
    to other point counts) equal those of the sensor tree's shards, WebDataset and HDF5."""
    from vipcdata.loaders import HDF5Pairs, ShardStream, StreamConfig
    from vipcdata.pairs import PairConfig
    from vipcdata.streaming.pairs import PreparedObject, sensor_view

    kinect = PRESETS["kinect-like"]
    h5 = HDF5Pairs(sensor_trees / "clean-shards" / "train.h5", PairConfig(sensor=kinect))
    checked = 0
    for k in range(len(h5.objects)):
        sample = h5.objects[k]
        obj = PreparedObject(sample, h5.pairs)
        key = layout.ObjectKey(sample.synset, sample.model)
        for v in range(sample.views):
            want = layout.read_dat(layout.partial_path(sensor_trees / "kinect", key, v))
            clean = layout.read_dat(layout.partial_path(sensor_trees / "clean", key, v))
            got = sensor_view(obj, v, seed=v)
            assert got.dtype == np.float32 and np.array_equal(got, want)
            assert not np.array_equal(got, clean)
            checked += 1
    assert checked >= 8
    for points in (384, 200, 500):
        pairs = dict(points=points, sampling="random")
        streams = [ShardStream(sensor_trees / name / "train.json", StreamConfig(
            batch_size=4, mode="once", shuffle=False, pairs=PairConfig(**pairs, sensor=s)))
            for name, s in (("clean-shards", kinect), ("kinect-shards", None))]
        batches = [list(stream) for stream in streams]
        assert len(batches[0]) == len(batches[1]) > 0
        for a, b in zip(*batches):
            assert a.keys() == b.keys()
            for name in a:
                same = torch.equal(a[name], b[name]) if isinstance(a[name], torch.Tensor) \
                    else a[name] == b[name]
                assert same, (points, name)
    maps = [HDF5Pairs(sensor_trees / name / "train.h5", PairConfig(sensor=s))
            for name, s in (("clean-shards", kinect), ("kinect-shards", None))]
    for k in range(len(maps[0])):
        assert np.array_equal(maps[0][k]["partial"], maps[1][k]["partial"])


def test_per_epoch_sensor_noise_changes_with_the_epoch_and_fixed_does_not(sensor_trees):
    from vipcdata.loaders import HDF5Pairs
    from vipcdata.pairs import PairConfig

    path = sensor_trees / "clean-shards" / "train.h5"
    kinect = PRESETS["kinect-like"]
    fresh = HDF5Pairs(path, PairConfig(sensor=kinect, sensor_noise="per-epoch", points=384))
    fixed = HDF5Pairs(path, PairConfig(sensor=kinect, points=384))
    clean = HDF5Pairs(path, PairConfig(points=384))
    seen = {}
    for epoch in (0, 1):
        for name, data in (("fresh", fresh), ("fixed", fixed), ("clean", clean)):
            data.set_epoch(epoch)
            seen[name, epoch] = data[1]["partial"]
    assert np.array_equal(seen["fixed", 0], seen["fixed", 1])
    assert not np.array_equal(seen["fresh", 0], seen["fresh", 1])
    assert not np.array_equal(seen["fresh", 0], seen["fixed", 0])
    assert not np.array_equal(seen["fixed", 0], seen["clean", 0])
    fresh.set_epoch(0)
    assert np.array_equal(fresh[1]["partial"], seen["fresh", 0])  # seeded all the same
    with pytest.raises(ValueError, match="sensor_noise"):
        PairConfig(sensor_noise="daily")


def test_a_sensor_on_shards_without_depth_maps_is_one_error_with_the_fix(sensor_trees):
    from vipcdata.loaders import HDF5Pairs, ShardStream, StreamConfig
    from vipcdata.pairs import PairConfig, expand
    from vipcdata.storage.codec import SampleError

    cfg = PairConfig(sensor=PRESETS["kinect-like"])
    shards = sensor_trees / "kinect-shards"
    for make in (lambda: ShardStream(shards / "train.json", StreamConfig(pairs=cfg)),
                 lambda: HDF5Pairs(shards / "train.h5", cfg)):
        with pytest.raises(ValueError, match=r"kinect-shards.*no depth maps.*vipc shard --depth"):
            make()
    sample = HDF5Pairs(shards / "train.h5").objects[0]  # e.g. from shard URLs: per sample
    with pytest.raises(SampleError, match=r"train\.h5: sample .* no depth maps.*--depth"):
        expand(sample, cfg, 0)[0].make()
