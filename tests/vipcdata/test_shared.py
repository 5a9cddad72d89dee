"""The shared modules every stage uses: farthest point sampling, compositing, depth codes, and
the import rules of the package layout."""

import ast
import sys
from pathlib import Path

import numpy as np
import pytest
from _reference import naive_farthest_point_indices

import vipcdata
from vipcdata.geometry import farthest_point_indices
from vipcdata.images import DEPTH_LEVELS, composite, decode_depth, encode_depth


def test_farthest_point_indices_against_the_naive_reference():
    rng = np.random.default_rng(3)
    pts = rng.random((3, 50, 3), dtype=np.float32)
    start = np.array([0, 17, 49])
    valid = rng.random((3, 50)) > 0.6
    valid[np.arange(3), start] = True
    got = farthest_point_indices(pts, 30, start)
    masked = farthest_point_indices(pts, 40, start, valid)  # more than the ~20 valid points
    assert got.dtype == np.int64 and got.shape == (3, 30)
    for b in range(3):
        assert np.array_equal(got[b], naive_farthest_point_indices(pts[b], 30, int(start[b])))
        assert np.array_equal(masked[b],
                              naive_farthest_point_indices(pts[b], 40, int(start[b]), valid[b]))
    # One cloud (N, 3) gives (count,) and the same picks as its row in a batch.
    single = farthest_point_indices(pts[1].astype(np.float64), 30, 17)
    assert single.shape == (30,) and np.array_equal(single, got[1])
    assert np.array_equal(farthest_point_indices(pts[0], 30), got[0])  # default start 0
    with pytest.raises(ValueError, match="cannot pick 51 of 50"):
        farthest_point_indices(pts, 51)


def test_composite_against_the_exact_formula_for_every_colour_and_alpha():
    """All 256 x 256 (colour, alpha) pairs on black, white and a grey: round((c a + g (255 - a))
    / 255) computed in exact rational arithmetic."""
    c, a = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
    planes = np.stack([c, c[::-1], c.T, a]).astype(np.uint8)  # (4, 256, 256)
    for background, grey in (("black", 0), ("white", 255), (235, 235), (1, 1)):
        got = composite(planes, background)
        num = planes[:3].astype(np.int64) * a + grey * (255 - a)
        want = (2 * num + 255) // 510  # nearest integer of num / 255 (no ties: 255 is odd)
        assert got.dtype == np.uint8 and np.array_equal(got, want), background
    out = np.zeros((3, 256, 256), np.uint8)
    assert composite(planes, "white", out) is out and np.array_equal(out, composite(planes, 255))
    assert np.array_equal(composite(planes, "drop"), planes[:3])
    assert np.array_equal(composite(planes[:3], "black"), planes[:3])  # no alpha: as stored
    with pytest.raises(ValueError, match="background"):
        composite(planes, "grey")


def test_composite_of_a_crop_equals_composite_of_the_whole_image():
    rng = np.random.default_rng(1)
    for channels in (4, 3):
        full = np.zeros((channels, 40, 40), np.uint8)
        full[:, 7:30, 12:21] = rng.integers(0, 256, (channels, 23, 9))
        crop = full[:, 7:30, 12:21]
        for background in ("black", "white", "drop", 235):
            out = np.full((3, 40, 40), 99, np.uint8)  # stale values must all be overwritten
            assert composite(crop, background, out, at=(7, 12)) is out
            assert np.array_equal(out, composite(full, background)), (channels, background)
        out = np.zeros((3, 40, 40), np.uint8)
        assert np.array_equal(composite(full, "white", out, at=(0, 0)), composite(full, "white"))


def test_depth_codes_round_trip_within_one_step():
    rng = np.random.default_rng(0)
    near, far = 1.2, 3.2
    depth = rng.uniform(near, far, (32, 32)).astype(np.float32)
    depth[rng.random((32, 32)) < 0.3] = 0.0  # background
    code = encode_depth(depth, near, far)
    assert code.dtype == np.uint16 and ((code == 0) == (depth == 0)).all()
    back = decode_depth(code, near, far)
    step = (far - near) / DEPTH_LEVELS
    assert np.abs(back - depth).max() <= 0.5 * step + 1e-6 and (back[depth == 0] == 0).all()


# Shared modules import only each other; a stage imports the shared modules, itself, and the
# stages it builds on (streaming reads the sample format of storage). The CLI and the stable
# public names sit on top.
SHARED = {"layout", "cameras", "geometry", "fps_kernel", "images", "drawing", "executors", "sensors",
          "sensor_kernel"}
ALLOWED = {"shared": {"shared"}, "generation": {"shared", "generation"},
           "storage": {"shared", "storage"}, "streaming": {"shared", "storage", "streaming"}}
TOP = {"cli", "loaders", "pairs", "augment", "wds", "__init__"}


def _group(parts: list[str]) -> str:
    head = parts[0]
    if head in SHARED:
        return "shared"
    return head if head in ALLOWED else "top"


def test_package_layout_has_no_back_edges():
    root = Path(vipcdata.__file__).parent
    seen = set()
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        assert parts[-1] not in sys.stdlib_module_names, f"{path} shadows the standard library"
        here = _group(parts)
        seen.add(here)
        if here == "top":
            assert parts[0] in TOP, f"{path}: a module outside the stages and shared modules"
            continue
        package = parts[:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package[:len(package) - (node.level - 1)]
                targets = [base + node.module.split(".")] if node.module else \
                    [base + [a.name] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("vipcdata"):
                targets = [node.module.split(".")[1:]]
            else:
                continue
            for target in targets:
                there = _group(target) if target else "top"
                assert there in ALLOWED[here], \
                    f"{path.relative_to(root)}: {here} imports {'.'.join(target)} ({there})"
    assert seen == {"shared", "generation", "storage", "streaming", "top"}


def test_stable_public_names_are_the_implementations():
    from vipcdata import augment, loaders, pairs, wds
    from vipcdata.streaming import augment as s_augment
    from vipcdata.streaming import collate, contract, hdf5_dataset, shardlist, stream, transport
    from vipcdata.streaming import loaders as s_loaders
    from vipcdata.streaming import pairs as s_pairs
    from vipcdata.streaming import wds as s_wds

    homes = ((loaders, (stream, shardlist, hdf5_dataset, transport, s_loaders)),
             (pairs, (s_pairs, collate, contract)), (augment, (s_augment,)),
             (wds, (s_wds,)))
    for public, impls in homes:
        assert public.__all__
        for name in public.__all__:
            impl = next(m for m in impls if name in vars(m))
            assert getattr(public, name) is getattr(impl, name), name
