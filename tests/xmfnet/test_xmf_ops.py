import pytest
import torch
from _reference import naive_farthest_point_indices

from xmfnet import ops


def brute_sqdist(x, y):
    """(B, N, M) squared distances by explicit differences."""
    return ((x[:, :, None, :] - y[:, None, :, :]) ** 2).sum(-1)


@pytest.mark.parametrize("chunk", [None, 1, 37, 10_000])
def test_knn_points_matches_brute_force(chunk):
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(2, 50, 3, generator=g), torch.rand(2, 40, 3, generator=g)
    dists, idx = ops.knn_points(x, y, K=5, chunk_elements=chunk)
    ref_d, ref_i = brute_sqdist(x, y).topk(5, dim=2, largest=False)
    assert dists.shape == (2, 50, 5) and idx.shape == (2, 50, 5)
    assert torch.equal(idx, ref_i)
    torch.testing.assert_close(dists, ref_d, rtol=1e-5, atol=1e-6)


def test_knn_on_features_and_self():
    g = torch.Generator().manual_seed(1)
    f = torch.randn(3, 30, 16, generator=g)
    idx = ops.knn_indices(f, f, 4, chunk_elements=50)
    assert torch.equal(idx[..., 0], torch.arange(30).expand(3, 30))  # self first
    assert torch.equal(idx, brute_sqdist(f, f).topk(4, dim=2, largest=False).indices)


def test_compiled_k_smallest_equals_a_stable_sort():
    """The CPU selection behind knn_indices: the K smallest of each row by value, equal values
    by index (a stable sort's order), for K from 2 to M and rows full of ties."""
    from xmfnet.knn_kernel import smallest_k_indices

    g = torch.Generator().manual_seed(4)
    d = torch.randint(0, 6, (40, 25), generator=g).float()  # ties everywhere
    d[:20] = torch.rand(20, 25, generator=g)
    for K in (2, 7, 25):
        got = torch.empty((40, K), dtype=torch.long)
        smallest_k_indices(d.numpy(), K, got.numpy())
        assert torch.equal(got, torch.sort(d, dim=1, stable=True).indices[:, :K])


@pytest.mark.parametrize("chunk", [None, 1, 100])
def test_nearest_neighbours_both_directions(chunk):
    g = torch.Generator().manual_seed(2)
    x, y = torch.rand(3, 33, 3, generator=g), torch.rand(3, 21, 3, generator=g)
    nn = ops.nearest_neighbours(x, y, chunk_elements=chunk)
    full = brute_sqdist(x, y)
    d_xy, i_xy = full.min(2)
    d_yx, i_yx = full.min(1)
    assert torch.equal(nn.idx_xy, i_xy) and torch.equal(nn.idx_yx, i_yx)
    torch.testing.assert_close(nn.dist_xy, d_xy, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(nn.dist_yx, d_yx, rtol=1e-5, atol=1e-7)


def test_chamfer_values_and_gradients_match_full_matrix():
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 17, 3, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(2, 11, 3, generator=g, dtype=torch.float64, requires_grad=True)
    for norm in (1, 2):
        full = brute_sqdist(x, y)
        a, b = full.min(2).values, full.min(1).values
        ref = (0.5 * (a.sqrt().mean(1) + b.sqrt().mean(1)) if norm == 1 else a.mean(1) + b.mean(1)).mean()
        gx_ref, gy_ref = torch.autograd.grad(ref, (x, y))
        got = ops.chamfer_distance(x, y, norm=norm, chunk_elements=5)
        gx, gy = torch.autograd.grad(got, (x, y))
        torch.testing.assert_close(got, ref)
        torch.testing.assert_close(gx, gx_ref)
        torch.testing.assert_close(gy, gy_ref)
    per = ops.chamfer_distance(x, y, norm=2, reduction="none")
    assert per.shape == (2,)


def test_chamfer_gradcheck():
    g = torch.Generator().manual_seed(4)
    x = torch.rand(2, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: ops.chamfer_distance(a, b, norm=1), (x, y))
    assert torch.autograd.gradcheck(lambda a, b: ops.chamfer_distance(a, b, norm=2, chunk_elements=1), (x, y))
    assert torch.autograd.gradcheck(lambda a, b: ops.knn_points(a, b, 3)[0], (x, y))


def test_chamfer_identical_clouds_has_finite_zero_gradient():
    x = torch.rand(1, 8, 3, requires_grad=True)
    loss = ops.chamfer_distance(x, x.detach().clone(), norm=1)
    loss.backward()
    assert loss.item() < 1e-5
    assert torch.isfinite(x.grad).all()


def test_chamfer_memory_is_bounded_by_blocks(monkeypatch):
    """B=32, N=2048: no distance block above the CPU budget (a full matrix is 134M floats)."""
    sizes = []
    real_bmm = torch.bmm

    def recording_bmm(a, b):
        out = real_bmm(a, b)
        sizes.append(out.numel())
        return out

    monkeypatch.setattr(torch, "bmm", recording_bmm)
    x = torch.rand(32, 2048, 3, requires_grad=True)
    y = torch.rand(32, 2048, 3)
    ops.chamfer_distance(x, y).backward()
    assert sizes and max(sizes) <= ops.DEFAULT_CHUNK_ELEMENTS["cpu"] < 32 * 2048 * 2048
    assert torch.isfinite(x.grad).all()


def test_fps_matches_reference_and_is_prefix_stable():
    g = torch.Generator().manual_seed(5)
    pts = torch.rand(3, 64, 3, generator=g)
    sampled, idx = ops.sample_farthest_points(pts, 16)
    for b in range(3):
        assert idx[b].tolist() == naive_farthest_point_indices(pts[b], 16, start=0).tolist()
    torch.testing.assert_close(sampled, ops.gather_points(pts, idx))
    _, idx8 = ops.sample_farthest_points(pts, 8)
    assert torch.equal(idx8, idx[:, :8])


def test_fps_compiled_cpu_path_equals_the_tensor_loop():
    """On CPU float32 FPS runs as one compiled call (vipcdata's); it must pick exactly what the
    batched tensor loop (the path of other devices) picks, ties included (duplicated points)."""
    from vipcdata.geometry import farthest_point_indices

    g = torch.Generator().manual_seed(9)
    pts = torch.rand(4, 300, 3, generator=g)
    pts[:, 150:] = pts[:, :150]  # every point twice: distances tie everywhere
    start = torch.randint(300, (4,), generator=g)
    for K in (1, 37, 300):
        loop = torch.empty((4, K), dtype=torch.long)
        ops._farthest_point_loop(pts, start.clone(), loop)
        compiled = torch.from_numpy(farthest_point_indices(pts.numpy(), K, start.numpy()))
        assert torch.equal(compiled, loop)
    _, idx = ops.sample_farthest_points(pts, 37)
    _, idx64 = ops.sample_farthest_points(pts.double(), 37)  # float64: the tensor loop
    assert torch.equal(idx, idx64)


def test_fps_random_start_uses_generator():
    pts = torch.rand(4, 40, 3, generator=torch.Generator().manual_seed(6))
    _, a = ops.sample_farthest_points(pts, 10, random_start=True, generator=torch.Generator().manual_seed(1))
    _, b = ops.sample_farthest_points(pts, 10, random_start=True, generator=torch.Generator().manual_seed(1))
    starts = torch.randint(40, (4,), generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert torch.equal(a[:, 0], starts)
    for i in range(4):
        assert a[i].tolist() == naive_farthest_point_indices(pts[i], 10, start=int(starts[i])).tolist()
    with pytest.raises(ValueError):
        ops.sample_farthest_points(pts, 41)


def test_gather_points_shapes_and_values():
    pts = torch.arange(2 * 5 * 2, dtype=torch.float32).view(2, 5, 2)
    idx = torch.tensor([[[0, 4], [1, 1]], [[3, 2], [0, 0]]])
    out = ops.gather_points(pts, idx)
    assert out.shape == (2, 2, 2, 2)
    for b in range(2):
        for i in range(2):
            for j in range(2):
                assert torch.equal(out[b, i, j], pts[b, idx[b, i, j]])


@pytest.mark.parametrize("chunk", [None, 7])
def test_nearest_ties_resolve_to_the_lowest_index(chunk):
    # y holds every point twice (second copy 5 rows later): the first copy must win, in both
    # directions and for K=1 knn, as argmin on the full matrix would pick.
    g = torch.Generator().manual_seed(3)
    base = torch.rand(2, 5, 3, generator=g)
    y = torch.cat([base, base], dim=1)
    x = base + 1e-3 * torch.rand(2, 5, 3, generator=g)
    nn = ops.nearest_neighbours(x, y, chunk_elements=chunk)
    full = torch.cdist(x, y) ** 2
    assert torch.equal(nn.idx_xy, full.argmin(2))
    assert torch.equal(nn.idx_xy, torch.arange(5).expand(2, 5))
    assert torch.equal(ops.knn_indices(x, y, 1, chunk_elements=chunk)[..., 0], full.argmin(2))
    back = ops.nearest_neighbours(y, y, chunk_elements=chunk)
    assert torch.equal(back.idx_xy, torch.arange(5).repeat(2).expand(2, 10))
    assert torch.equal(back.idx_yx, torch.arange(5).repeat(2).expand(2, 10))
