import math

import pytest
import torch

from xmfnet.losses import (
    chamfer_l1,
    density_aware_chamfer,
    log_kernel,
    rendering_loss,
    rendering_loss_mse,
    sampled_log_kernel,
    silhouette_edge_band,
    soft_fscore_loss,
    weighted_chamfer,
)
from xmfnet.metrics import completion_metrics

# pred P = {p0=(0,0,0), p1=(1,0,0)}, target T = {t0=(0,0,0), t1=(0,2,0)}
#   P -> T: d(p0)=0 (t0), d(p1)=1 (t0, vs sqrt 5)          mean 0.5
#   T -> P: d(t0)=0 (p0), d(t1)=2 (p0, vs sqrt 5)          mean 1.0
#   query counts: t0 is the NN of both p0, p1 -> 2; p0 is the NN of both t0, t1 -> 2
P = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
T = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]]])


def test_chamfer_l1_hand_value():
    assert chamfer_l1(P, T).item() == pytest.approx((0.5 + 1.0) / 2)


def test_weighted_chamfer_hand_value():
    assert weighted_chamfer(P, T, beta=0.25).item() == pytest.approx(0.25 * 0.5 + 0.75 * 1.0)
    assert weighted_chamfer(P, T, beta=1.0).item() == pytest.approx(0.5)
    assert weighted_chamfer(P, T, beta=0.5).item() == pytest.approx(chamfer_l1(P, T).item())


def test_dcd_hand_value():
    alpha = 1.0
    term_p = ((1 - math.exp(0) / 2) + (1 - math.exp(-alpha * 1.0) / 2)) / 2
    term_t = ((1 - math.exp(0) / 2) + (1 - math.exp(-alpha * 2.0) / 2)) / 2
    assert density_aware_chamfer(P, T, alpha=alpha).item() == pytest.approx((term_p + term_t) / 2, rel=1e-6)
    # squared distances inside the exponential: d^2 = 1 and 4
    term_t_sq = ((1 - 1 / 2) + (1 - math.exp(-alpha * 4.0) / 2)) / 2
    got = density_aware_chamfer(P, T, alpha=alpha, squared=True).item()
    assert got == pytest.approx((term_p + term_t_sq) / 2, rel=1e-6)


def test_reference_code_loss_forms_hand_values():
    """The authors' code's forms: squared weighted Chamfer (0.75 on target -> pred), and DCD with
    squared d, n^-0.5 count weights (+1e-6), 0.75 on target -> pred and the size factors."""
    assert weighted_chamfer(P, T, beta=0.25, squared=True).item() == pytest.approx(0.25 * 0.5 + 0.75 * 2.0)
    # A target of 1 point: p0, p1 both have t0 as neighbour (count 2); t0's neighbour is p0 (count 1).
    pred = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    target = torch.tensor([[[0.0, 0.0, 0.05]]])
    a = 40.0
    d_p = (0.0025, 0.0125)  # squared distances p -> t0
    term_p = sum(1 - math.exp(-a * d) * (2 / 1) / (2 ** 0.5 + 1e-6) for d in d_p) / 2
    term_t = 1 - math.exp(-a * 0.0025) * (1 / 2) / (1 ** 0.5 + 1e-6)
    got = density_aware_chamfer(pred, target, alpha=a, squared=True, count_power=0.5, target_weight=0.75,
                                size_factor=True, count_eps=1e-6).item()
    assert got == pytest.approx(0.25 * term_p + 0.75 * term_t, rel=1e-6)


def _brute_soft_fscore(pred, target, tau, softness):
    """Per-cloud soft F from the full distance matrix, point by point."""
    out = []
    for p, t in zip(pred, target):
        d = ((p[:, None, :] - t[None, :, :]) ** 2).sum(-1)
        s = lambda v: 1 / (1 + math.exp(-(tau - v) / (softness * tau)))
        prec = sum(s(v.item()) for v in d.min(1).values) / len(p)
        rec = sum(s(v.item()) for v in d.min(0).values) / len(t)
        out.append(2 * prec * rec / (prec + rec))
    return out


def test_soft_fscore_loss_matches_brute_force_and_tends_to_the_metric():
    g = torch.Generator().manual_seed(3)
    pred = torch.rand(2, 40, 3, generator=g) * 0.3
    target = torch.rand(2, 50, 3, generator=g) * 0.3
    tau = 2e-3
    expected = 1 - sum(_brute_soft_fscore(pred, target, tau, 0.25)) / 2
    assert soft_fscore_loss(pred, target, tau, 0.25).item() == pytest.approx(expected, rel=1e-5)
    hard = completion_metrics(pred, target, threshold=tau)["fscore"].mean().item()
    assert 0.05 < hard < 0.95  # the counts are neither empty nor full: the comparison means something
    assert soft_fscore_loss(pred, target, tau, 1e-4).item() == pytest.approx(1 - hard, abs=1e-3)


def test_soft_fscore_loss_pulls_a_point_just_outside_the_radius_inward():
    target = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    outside = (1e-3 * 1.3) ** 0.5  # squared distance 1.3 tau
    pred = torch.tensor([[[outside, 0.0, 0.0], [1.0, 0.0, 0.0]]], requires_grad=True)
    soft_fscore_loss(pred, target, 1e-3, 0.25).backward()
    assert pred.grad[0, 0, 0] > 0  # descending moves it toward its neighbour at the origin
    far = torch.tensor([[[0.5, 0.0, 0.0], [1.0, 0.0, 0.0]]], requires_grad=True)
    soft_fscore_loss(far, target, 1e-3, 0.25).backward()
    assert far.grad[0, 0].abs().max() < 1e-6 * pred.grad[0, 0, 0]  # saturated far away: Chamfer's job


def test_sampled_log_kernel_values():
    k = sampled_log_kernel(11, 1.5).double()
    s2 = 1.5 ** 2
    assert k.shape == (11, 11) and torch.equal(k, k.t()) and torch.equal(k, k.flip(0))
    assert k[5, 5].item() == pytest.approx(-2 / s2 / (2 * math.pi * s2), rel=1e-6)  # centre: -2 s^2 / s^4
    r2 = 25 + 25  # corner
    assert k[0, 0].item() == pytest.approx((r2 - 2 * s2) / s2 ** 2 * math.exp(-r2 / (2 * s2)) / (2 * math.pi * s2),
                                           rel=1e-5)


def test_rendering_loss_mse_hand_value():
    """A 9 x 9 square silhouette: pixels whose LoG response exceeds 0.02 weigh 0.4, the squared
    error is averaged over pixels."""
    sil = torch.zeros(1, 24, 24)
    sil[0, 8:17, 8:17] = 1.0
    response = torch.nn.functional.conv2d(sil[:, None], sampled_log_kernel()[None, None], padding=5)[0, 0]
    band = response > 0.02
    assert band.any() and not band[12, 12] and not band[0, 0]
    assert band[7, 12] and not band[8, 12]  # just outside the contour, not inside
    rendered = torch.full((1, 24, 24), 0.8) * sil  # the silhouette at 0.8: an error of 0.2 inside only
    assert rendering_loss_mse(rendered, sil).item() == pytest.approx(81 * 0.2 ** 2 / 576, rel=1e-6)
    halo = sil.clone()
    halo[0, 7, 12] = 1.0  # one wrong pixel in the band: weight 0.4, squared error 0.16
    assert rendering_loss_mse(halo, sil).item() == pytest.approx(0.16 / 576, rel=1e-6)
    assert rendering_loss_mse(sil.clone(), sil).item() == 0.0
    with pytest.raises(ValueError):
        rendering_loss_mse(rendered[:, :10], sil)


def test_dcd_is_zero_for_matching_clouds_and_batch_mean():
    x = torch.rand(2, 16, 3)
    assert density_aware_chamfer(x, x.clone(), alpha=40).item() == pytest.approx(0.0, abs=1e-6)
    batch = torch.cat([P, P]), torch.cat([T, x[:1, :2]])
    per = [density_aware_chamfer(batch[0][i : i + 1], batch[1][i : i + 1]).item() for i in range(2)]
    assert density_aware_chamfer(*batch).item() == pytest.approx(sum(per) / 2)


def test_losses_have_gradients():
    pred = torch.rand(2, 20, 3, requires_grad=True)
    target = torch.rand(2, 15, 3)
    for fn in (chamfer_l1, weighted_chamfer, density_aware_chamfer):
        pred.grad = None
        fn(pred, target).backward()
        assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0


def test_eval_metrics_hand_values():
    # pred -> gt squared distances: 0.01^2 = 1e-4 (< 1e-3) and 0.1^2 = 1e-2; gt -> pred: 1e-4 and 0.
    pred = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.1, 0.0]]])
    gt = torch.tensor([[[0.01, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    m = completion_metrics(pred, gt)
    d1 = [1e-4, 1e-2]  # pred p1 -> gt (1, 0, 0): 0.01
    d2 = [1e-4, 1e-2]  # gt (1,0,0) -> pred p1: 0.01
    assert m["cd"].item() == pytest.approx((sum(d1) / 2 + sum(d2) / 2) * 1e3, rel=1e-4)
    assert m["precision"].item() == pytest.approx(0.5) and m["recall"].item() == pytest.approx(0.5)
    assert m["fscore"].item() == pytest.approx(0.5)
    far = completion_metrics(pred, gt + 5.0)
    assert far["fscore"].item() == 0.0


def test_log_kernel_is_zero_sum_with_negative_centre():
    k = log_kernel(1.0)
    assert k.shape == (7, 7)
    assert abs(k.sum().item()) < 1e-5
    assert k[3, 3] < 0 and k[3, 3] == k.min()


def test_edge_band_on_vertical_edge():
    sil = torch.zeros(1, 1, 16, 16)
    sil[..., :8] = 1.0  # inside: columns 0..7; the contour lies between columns 7 and 8
    band = silhouette_edge_band(sil, sigma=1.0, band=2)[0]
    cols = band.any(0).nonzero().flatten().tolist()
    assert cols == [5, 6, 7, 8, 9, 10]
    assert band[:, 5:11].all()  # whole columns: no spurious edges at the image border
    assert not silhouette_edge_band(torch.zeros(1, 16, 16)).any()
    assert silhouette_edge_band(sil, band=0)[0].any(0).nonzero().flatten().tolist() == [7, 8]


def test_rendering_loss_weights():
    sil = torch.zeros(1, 1, 16, 16)
    sil[..., 4:12, 4:12] = 1.0
    band = silhouette_edge_band(sil)[0]
    inside = sil[0, 0] > 0
    empty = torch.zeros(1, 16, 16)
    expected = (0.4 * (band & inside).sum() + 1.0 * (~band & inside).sum()).item() / 256
    assert rendering_loss(empty, sil, eps=0.4).item() == pytest.approx(expected)
    assert rendering_loss(sil[:, 0], sil).item() == 0.0
    # soft target values are binarised at 0.5
    assert rendering_loss(sil[:, 0], 0.6 * sil).item() == 0.0
    # no contour -> weight 1 everywhere: plain mean absolute error
    assert rendering_loss(torch.ones(1, 16, 16), torch.zeros(1, 16, 16)).item() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        rendering_loss(torch.zeros(1, 8, 8), sil)


def test_edge_band_follows_a_curved_contour():
    yy, xx = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    inside = ((xx - 23.3) ** 2 + (yy - 24.1) ** 2) <= 14.0**2
    band = silhouette_edge_band(inside.float()[None], sigma=1.0, band=2)[0]
    # contour pixels: inside with an outside 4-neighbour
    pad = torch.nn.functional.pad(inside[None, None].float(), (1, 1, 1, 1), value=0)[0, 0] > 0
    nb_out = ~pad[:-2, 1:-1] | ~pad[2:, 1:-1] | ~pad[1:-1, :-2] | ~pad[1:-1, 2:]
    contour = inside & nb_out
    assert band[contour].all()
    cy, cx = contour.nonzero(as_tuple=True)
    dist = ((yy[..., None] - cy) ** 2 + (xx[..., None] - cx) ** 2).sqrt().amin(-1)
    assert not band[dist > 4.5].any()  # nothing far from the contour
    assert band[dist <= 1.0].all()
