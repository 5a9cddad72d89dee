"""xmfnet.refine: the vectorised refinement against a per-point reference, points far from the
partial untouched, points near it ending on its surface, and the spec's checks."""

import math

import pytest
import torch

from xmfnet import refine as refine_module
from xmfnet.refine import METHODS, RefineSpec, refine_to_partial


def reference(partial, completion, snap, method, k):
    """One point at a time: the nearest k by sorting all its distances, the plane's normal as the
    last right singular vector of the neighbours about their mean (in double)."""
    out = completion.clone().double()
    for b in range(completion.shape[0]):
        pts = partial[b].double()
        for i in range(completion.shape[1]):
            x = out[b, i].clone()
            dists = sorted((math.dist(x.tolist(), q.tolist()), j) for j, q in enumerate(pts))
            if dists[0][0] >= snap:
                continue
            near = pts[[j for _, j in dists[:1 if method == "nearest" else min(k, len(pts))]]]
            if method == "nearest":
                out[b, i] = near[0]
                continue
            centre = near.mean(0)
            if method == "mean":
                out[b, i] = centre
                continue
            normal = torch.linalg.svd(near - centre)[2][-1]
            out[b, i] = x - torch.dot(x - centre, normal) * normal
    return out.float()


def _clouds(seed=0, b=2, n=60, m=90):
    """A partial on a bumpy sheet and a completion: near copies of it (jittered off the sheet) and
    points far above it (the hidden side)."""
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(b, n, 2, generator=g) * 2 - 1
    partial = torch.cat([uv, 0.1 * torch.sin(3 * uv[..., :1]) * uv[..., 1:]], -1)
    near = partial[:, torch.randint(0, n, (m // 2,), generator=g)] + 0.03 * torch.randn(b, m // 2, 3, generator=g)
    far = torch.rand(b, m - m // 2, 3, generator=g) + torch.tensor([0.0, 0.0, 1.0])
    return partial, torch.cat([near, far], 1)


@pytest.mark.parametrize("method", METHODS)
def test_matches_the_per_point_reference(method, monkeypatch):
    partial, completion = _clouds()
    monkeypatch.setattr(refine_module, "CHUNK", 7)  # several chunks, the last one short
    got = refine_to_partial(partial, completion, snap=0.06, method=method, neighbours=5)
    want = reference(partial, completion, 0.06, method, 5)
    assert got.shape == completion.shape
    assert torch.allclose(got, want, atol=1e-5)
    moved = (got != completion).any(-1)
    assert 0 < moved.sum() < moved.numel()  # the snap distance both moves and keeps points


@pytest.mark.parametrize("method", METHODS)
def test_points_far_from_the_partial_are_untouched(method):
    partial, completion = _clouds(seed=1)
    far = torch.cdist(completion, partial).min(-1).values >= 0.2
    got = refine_to_partial(partial, completion, snap=0.2, method=method)
    assert far.any()
    assert torch.equal(got[far], completion[far])


def test_points_near_a_plane_end_on_it():
    """On a flat partial every near point lands on the plane (z = 0.5) without sliding along it."""
    g = torch.Generator().manual_seed(2)
    partial = torch.cat([torch.rand(1, 200, 2, generator=g), torch.full((1, 200, 1), 0.5)], -1)
    completion = torch.cat([torch.rand(1, 50, 2, generator=g) * 0.8 + 0.1,
                            0.5 + 0.04 * torch.randn(1, 50, 1, generator=g).clamp(-2, 2)], -1)
    got = refine_to_partial(partial, completion, snap=0.5, method="plane")
    assert torch.allclose(got[..., 2], torch.full_like(got[..., 2], 0.5), atol=1e-5)
    assert torch.allclose(got[..., :2], completion[..., :2], atol=1e-6)


def test_nearest_puts_each_near_point_on_a_partial_point():
    partial, completion = _clouds(seed=3)
    got = refine_to_partial(partial, completion, snap=0.1, method="nearest")
    near = torch.cdist(completion, partial).min(-1).values < 0.1
    on_a_point = (got[:, :, None] == partial[:, None]).all(-1).any(-1)
    assert near.any() and on_a_point[near].all() and not on_a_point[~near].any()


def test_the_spec_is_off_by_default_and_checks_its_values():
    partial, completion = _clouds()
    assert RefineSpec().apply(partial, completion) is completion
    on = RefineSpec(snap=0.06, neighbours=5)
    assert torch.equal(on.apply(partial, completion),
                       refine_to_partial(partial, completion, 0.06, on.method, 5))
    with pytest.raises(ValueError, match="snap"):
        RefineSpec(snap=-1)
    with pytest.raises(ValueError, match="plane needs at least 3"):
        RefineSpec(snap=0.1, neighbours=2)
    with pytest.raises(ValueError, match="method"):
        RefineSpec(method="mesh")


def test_refuses_clouds_of_the_wrong_shape():
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        refine_to_partial(torch.zeros(1, 5, 2), torch.zeros(1, 5, 3), 0.1)
    with pytest.raises(ValueError, match="batch"):
        refine_to_partial(torch.zeros(2, 5, 3), torch.zeros(1, 5, 3), 0.1)
