import math

import pytest
import torch

from xmfnet.losses import rendering_loss
from xmfnet.render import project_points, radius_in_pixels, render_silhouette
from xmfnet.synthetic import camera


def pinhole(f, cx, cy, batch=1, dtype=torch.float32):
    K = torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=dtype).expand(batch, 3, 3)
    R = torch.eye(3, dtype=dtype).expand(batch, 3, 3)
    t = torch.zeros(batch, 3, dtype=dtype)
    return K, R, t


def test_projection_follows_opencv_convention():
    K, R, t = pinhole(100.0, 10.0, 20.0)
    # rotate 90 deg about z and shift: checks X_c = R X + t and u = fx X/Z + cx
    R = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    t = torch.tensor([[0.1, 0.0, 1.0]])
    X = torch.tensor([[[0.2, 0.3, 1.0], [0.0, 0.0, 1.0]]])
    uv, z = project_points(X, K, R, t)
    cam = X @ R.transpose(1, 2) + t
    assert torch.allclose(z, cam[..., 2])
    torch.testing.assert_close(uv[..., 0], 100 * cam[..., 0] / cam[..., 2] + 10)
    torch.testing.assert_close(uv[..., 1], 100 * cam[..., 1] / cam[..., 2] + 20)


def test_single_splat_profile_and_pixel_convention():
    H, W = 12, 20
    radius = 0.5  # r_px = 0.5 * min(12, 20) / 2 = 3 pixels
    assert radius_in_pixels(radius, (H, W)) == 3.0
    K, R, t = pinhole(50.0, 0.0, 0.0)
    # the point projects to (u, v) = (7, 4): pixel column 7, row 4
    X = torch.tensor([[[7.0 / 50.0 * 2.0, 4.0 / 50.0 * 2.0, 2.0]]])
    img = render_silhouette(X, K, R, t, (H, W), radius)
    assert img.shape == (1, H, W)
    for (row, col) in [(4, 7), (4, 9), (6, 8), (5, 5), (1, 7), (4, 10), (0, 0)]:
        d2 = (col - 7) ** 2 + (row - 4) ** 2
        expect = max(0.0, 1 - d2 / 9.0) ** 2
        assert img[0, row, col].item() == pytest.approx(min(expect, 1 - 1e-4), abs=1e-5), (row, col)
    assert (img > 0).sum().item() == sum(1 for i in range(-3, 4) for j in range(-3, 4) if i * i + j * j < 9)


def test_compositing_and_culling():
    K, R, t = pinhole(10.0, 4.0, 4.0)
    a = torch.tensor([[[0.0, 0.0, 1.0]]])  # at pixel (4, 4)
    b = torch.tensor([[[0.1, 0.0, 1.0]]])  # at pixel (5, 4)
    ia, ib = (render_silhouette(p, K, R, t, (9, 9), 0.6) for p in (a, b))
    both = render_silhouette(torch.cat([a, b], 1), K, R, t, (9, 9), 0.6)
    torch.testing.assert_close(both, 1 - (1 - ia) * (1 - ib))
    behind = torch.tensor([[[0.0, 0.0, -1.0], [50.0, 0.0, 1.0]]])  # behind the camera / off-image
    assert render_silhouette(behind, K, R, t, (9, 9), 0.6).abs().sum() == 0


def test_pytorch3d_style_points_against_a_per_pixel_loop():
    """profile="linear", points_per_pixel=K, value=v (the authors' renderer settings): each pixel
    is v (1 - prod (1 - alpha)) over the K covering points nearest in depth, alpha = 1 - d^2 / r^2;
    compared with an explicit loop over pixels and points."""
    g = torch.Generator().manual_seed(0)
    H = W = 14
    K, R, t = pinhole(40.0, 6.5, 6.5, dtype=torch.float64)
    pts = torch.cat([(torch.rand(1, 40, 2, generator=g, dtype=torch.float64) - 0.5) * 0.25,
                     1.0 + torch.rand(1, 40, 1, generator=g, dtype=torch.float64)], -1)
    pts[..., :2] *= pts[..., 2:]  # spread in the image whatever the depth
    radius, k, value = 0.4, 3, 0.8
    img = render_silhouette(pts, K, R, t, (H, W), radius, profile="linear", points_per_pixel=k, value=value)
    uv, depth = project_points(pts, K, R, t)
    r2 = radius_in_pixels(radius, (H, W)) ** 2
    most = 0
    for row in range(H):
        for col in range(W):
            cover = sorted((float(depth[0, n]), 1 - float(((uv[0, n] - torch.tensor([col, row])) ** 2).sum()) / r2)
                           for n in range(40) if float(((uv[0, n] - torch.tensor([col, row])) ** 2).sum()) < r2)
            most = max(most, len(cover))
            through = math.prod(1 - min(a, 1 - 1e-4) for _, a in cover[:k])
            assert img[0, row, col].item() == pytest.approx(value * (1 - through), abs=1e-9), (row, col)
    assert most > k  # some pixels had more covering points than are kept
    full = render_silhouette(pts, K, R, t, (H, W), radius, profile="linear")
    assert (full >= img / value - 1e-12).all() and (full > img / value + 1e-6).any()


def test_renderer_gradcheck():
    K, R, t = pinhole(6.0, 3.5, 3.5, dtype=torch.float64)
    pts = torch.tensor([[[0.05, -0.02, 1.0], [-0.13, 0.11, 1.1], [0.2, 0.21, 0.9]]], dtype=torch.float64,
                       requires_grad=True)
    fn = lambda p: render_silhouette(p, K, R, t, (8, 8), radius=0.6)  # r_px = 2.4
    assert torch.autograd.gradcheck(fn, (pts,), eps=1e-6, atol=1e-5)


def test_optimising_points_matches_target_silhouette():
    B, size = 2, 32
    K, R, t = camera(B, size)
    g = torch.Generator().manual_seed(0)
    target_pts = torch.randn(B, 300, 3, generator=g) * torch.tensor([0.5, 0.25, 0.3])
    radius = 0.12
    target = (render_silhouette(target_pts, K, R, t, (size, size), radius) >= 0.5).float()
    pts = (torch.randn(B, 300, 3, generator=g) * 0.2 + torch.tensor([0.3, -0.2, 0.0])).requires_grad_(True)
    opt = torch.optim.Adam([pts], lr=0.02)
    losses = []
    for _ in range(60):
        loss = rendering_loss(render_silhouette(pts, K, R, t, (size, size), radius), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.4 * losses[0]


def test_render_full_size_batch():
    """B=32 x 2048 points at 224x224 (the training shape; its speed is in tools/bench/train.py)."""
    B = 32
    K, R, t = camera(B, 224)
    pts = (torch.rand(B, 2048, 3) - 0.5).requires_grad_(True)
    sil = render_silhouette(pts, K, R, t)
    assert sil.shape[0] == B and sil.shape[-2:] == (224, 224)
    assert 0 <= sil.min() and sil.max() <= 1 and sil.amax(dim=(-2, -1)).min() > 0.5
    sil.sum().backward()
    assert (pts.grad.abs().sum(-1) > 0).float().mean() > 0.5  # gradients reach the points
    assert math.isfinite(pts.grad.abs().sum().item())
