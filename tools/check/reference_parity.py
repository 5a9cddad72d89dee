"""Side-by-side check: our XMFnet against the authors' code, same weights, same inputs.

Usage (needs a checkout of github diegovalsesia/XMFnet and torchvision, CPU is enough):
    python tools/check/reference_parity.py --reference-dir /path/to/XMFnet [--batch 4] [--seed 0]

For each network (supervised, weakly supervised) it builds theirs, gives it weights under which
a wrong layer shows (BatchNorm scales of both signs and non-trivial running statistics,
LayerNorms off identity, pooling scorers biased so that most scores are positive and the top-k
selection matters), converts their state dict with ``xmfnet.checkpoints.from_reference``, loads
it strictly into ours, and compares on unit-sphere clouds:
  * eval mode: outputs;
  * train mode (BatchNorm on batch statistics): outputs, the updated running statistics, and
    the gradients of a random linear function of the output with respect to every parameter.
It then compares the weakly supervised losses of the reference-code recipe with the authors'
own functions on the same clouds (their ``L2_ChamferLoss_weighted`` and ``calc_dcd``, with the
naive Chamfer stand-in) and our LoG kernel and squared-error rendering loss with the matrix
and expression written in their weak ``train.py``.
Exits 1 when any of these is past its gate: an output or loss by more than --tolerance
(default 1e-4, absolute; losses relative to their size past 1), a running statistic by more than
--stats-tolerance (default: --tolerance), a compared gradient by more than --grad-tolerance
relative to that parameter's largest reference gradient (default 0.1 in float32, 1e-6 with
--double). The float32 gradient gate is loose because gradients behind train-mode BatchNorms are
sums of nearly cancelling terms, whose rounding differs between two correct implementations; a
wrong layer moves them by the order of the gradient itself, and --double tells the two apart.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import torch

from xmfnet.checkpoints import from_reference, reference_config
from xmfnet.config import RECIPES
from xmfnet.losses import (
    density_aware_chamfer,
    rendering_loss_mse,
    sampled_log_kernel,
    weighted_chamfer,
)
from xmfnet.nn import XMFnet
from xmfnet.reference_code import load_reference_losses, load_reference_network, reference_forward


def discriminating_weights_(net: torch.nn.Module, generator: torch.Generator) -> None:
    """Perturb normalisation layers and pooling biases in place (see the module docstring)."""
    def uniform(t, lo, hi):
        return torch.rand(t.shape, generator=generator) * (hi - lo) + lo

    with torch.no_grad():
        for name, m in net.named_modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                sign = torch.where(torch.rand(m.weight.shape, generator=generator) < 0.25, -1.0, 1.0)
                m.weight.copy_(uniform(m.weight, 0.5, 1.5) * sign)
                m.bias.copy_(0.2 * torch.randn(m.bias.shape, generator=generator))
                m.running_mean.copy_(0.2 * torch.randn(m.running_mean.shape, generator=generator))
                m.running_var.copy_(uniform(m.running_var, 0.5, 2.0))
                m.num_batches_tracked.fill_(int(torch.randint(1, 1000, (), generator=generator)))
            elif isinstance(m, torch.nn.LayerNorm):
                m.weight.copy_(uniform(m.weight, 0.5, 1.5))
                m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=generator))
            elif name.endswith("score_layer"):
                m.bias.fill_(1.0)


def unit_sphere_clouds(batch: int, points: int, generator: torch.Generator) -> torch.Tensor:
    """(B, N, 3) noisy ellipsoid surfaces, centred and scaled into the unit sphere."""
    axes = 0.3 + 0.7 * torch.rand(batch, 1, 3, generator=generator)
    d = torch.randn(batch, points, 3, generator=generator)
    pts = d / d.norm(dim=-1, keepdim=True) * axes + 0.02 * torch.randn(batch, points, 3, generator=generator)
    pts = pts - pts.mean(1, keepdim=True)
    return pts / pts.norm(dim=-1).amax(1).view(-1, 1, 1)


def positive_score_fraction(net: torch.nn.Module, partial, image) -> float:
    """Share of points whose pooling score (max over neighbours, before ReLU) is > 0."""
    seen = []
    hooks = [m.register_forward_hook(lambda mod, inp, out: seen.append((out.amax(-1) > 0).float().mean().item()))
             for n, m in net.named_modules() if n.endswith("score_layer")]
    with torch.no_grad():
        reference_forward(net.eval(), partial, image)
    for h in hooks:
        h.remove()
    return min(seen)


def compare(reference_dir: Path, variant: str, batch: int, seed: int, dtype: torch.dtype = torch.float32) -> dict:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    theirs = load_reference_network(reference_dir, variant)
    discriminating_weights_(theirs, g)
    ours = XMFnet(reference_config(variant))
    ours.load_state_dict(from_reference(theirs.state_dict(), ours.config), strict=True)
    partial = unit_sphere_clouds(batch, 2048, g).to(dtype)
    image = torch.rand(batch, 3, 224, 224, generator=g).to(dtype)
    theirs.to(dtype)
    ours.to(dtype)
    result = {"variant": variant, "batch": batch, "positive_pool_scores": positive_score_fraction(theirs, partial, image)}

    with torch.no_grad():
        ref_out = reference_forward(theirs.eval(), partial, image)
        our_out = ours.eval()(partial, image)
    result["eval_max_abs_diff"] = (ref_out - our_out).abs().max().item()
    result["output_scale"] = ref_out.abs().max().item()

    theirs_t, ours_t = copy.deepcopy(theirs).train(), copy.deepcopy(ours).train()
    ref_out = reference_forward(theirs_t, partial, image)
    our_out = ours_t(partial, image)
    result["train_max_abs_diff"] = (ref_out - our_out).abs().max().item()
    probe = torch.randn(ref_out.shape, generator=g).to(dtype)
    (ref_out * probe).sum().backward()
    (our_out * probe).sum().backward()
    ref_state = theirs_t.state_dict(keep_vars=True)
    ref_grads = {k: (v.grad if v.grad is not None else torch.zeros_like(v)) if v.requires_grad else v.detach()
                 for k, v in ref_state.items()}
    ref_grads_ours = from_reference(ref_grads, ours.config)  # their gradients in our layout
    buffers = {k: v for k, v in ours_t.state_dict().items() if "running_" in k or "num_batches" in k}
    ref_in_ours = from_reference({k: v.detach() for k, v in ref_state.items()}, ours.config)
    result["running_stats_max_abs_diff"] = max(
        (ref_in_ours[k].float() - b.float()).abs().max().item() for k, b in buffers.items())
    # Per parameter, relative to that parameter's largest reference gradient; parameters
    # whose gradient is zero in exact arithmetic (biases followed by a train-mode BatchNorm)
    # hold rounding noise only and are left out: below 1e-6 of the largest gradient anywhere.
    scale = {name: ref_grads_ours[name].abs().max().item() for name, _ in ours_t.named_parameters()}
    floor = 1e-6 * max(scale.values())
    worst, worst_rel = "", 0.0
    for name, p in ours_t.named_parameters():
        if scale[name] <= floor:
            continue
        rel = (ref_grads_ours[name] - p.grad).abs().max().item() / scale[name]
        if rel > worst_rel:
            worst, worst_rel = name, rel
    result["grad_max_rel_diff"] = worst_rel
    result["grad_worst_parameter"] = worst
    result["grad_skipped_zero"] = sorted(n for n in scale if scale[n] <= floor)
    return result


def compare_losses(reference_dir: Path, seed: int) -> list[tuple[str, float, float]]:
    """(name, theirs, ours) for each weak-mode loss of the reference-code recipe."""
    theirs, kernel = load_reference_losses(reference_dir)
    cfg = RECIPES["reference-code"].train_config("weak")
    g = torch.Generator().manual_seed(seed)
    pred = unit_sphere_clouds(4, 2048, g)
    target = unit_sphere_clouds(4, 2048, g)
    small = unit_sphere_clouds(4, 1500, g)  # unequal sizes: the size factors matter
    rows = [("weighted Chamfer (squared, 0.75 / 0.25)", theirs.L2_ChamferLoss_weighted()(target, pred).item(),
             weighted_chamfer(pred, target, cfg.beta, cfg.wcd_squared).item())]
    for name, t in (("DCD, equal sizes", target), ("DCD, 2048 vs 1500 points", small)):
        ours = density_aware_chamfer(pred, t, cfg.dcd_alpha, cfg.dcd_squared, cfg.dcd_count_power,
                                     cfg.dcd_target_weight, cfg.dcd_size_factor, cfg.dcd_count_eps)
        rows.append((name, theirs.calc_dcd(pred, t)[0].mean().item(), ours.item()))
    rows.append(("11x11 LoG kernel (max abs difference)", 0.0, (sampled_log_kernel() - kernel).abs().max().item()))
    mask = torch.zeros(4, 224, 224)
    mask[:, 60:170, 80:150] = 1.0
    proj = (0.8 * mask + 0.3 * torch.rand(4, 224, 224, generator=g)).clamp(0, 1)
    # Their expression, with their matrix: mean(((proj - mask) * where(LoG(mask) > tau, 0.4, 1))^2).
    edge = torch.nn.functional.conv2d(mask.unsqueeze(1), kernel[None, None], padding="same").squeeze(1)
    theirs_render = torch.mean(((proj - mask) * torch.where(edge > cfg.render_log_threshold, 0.4, 1.0)) ** 2)
    rows.append(("rendering loss (squared error, LoG mask)", theirs_render.item(),
                 rendering_loss_mse(proj, mask, cfg.render_eps, cfg.render_log_threshold).item()))
    return rows


def gate_failures(rows: list[dict], losses: list[tuple[str, float, float]], tolerance: float,
                  grad_tolerance: float, stats_tolerance: float) -> list[str]:
    """One line per comparison past its gate (empty: every gate passed): ``rows`` are
    :func:`compare`'s results, ``losses`` :func:`compare_losses`'s."""
    bad = []
    for r in rows:
        for key, what, limit in (("eval_max_abs_diff", "eval-mode output", tolerance),
                                 ("train_max_abs_diff", "train-mode output", tolerance),
                                 ("running_stats_max_abs_diff", "running statistics", stats_tolerance),
                                 ("grad_max_rel_diff", "gradient (relative)", grad_tolerance)):
            if not r[key] <= limit:  # NaN fails too
                where = f" ({r['grad_worst_parameter']})" if key == "grad_max_rel_diff" else ""
                bad.append(f"{r['variant']}: {what} differs by {r[key]:.2e}{where}, gate {limit:g}")
    for name, a, b in losses:
        limit = tolerance * max(1.0, abs(a))
        if not abs(a - b) <= limit:
            bad.append(f"{name}: differs by {abs(a - b):.2e}, gate {limit:.2g}")
    return bad


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference-dir", required=True, type=Path, help="checkout of diegovalsesia/XMFnet")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=1e-4,
                        help="outputs and losses (absolute; losses relative past 1)")
    parser.add_argument("--grad-tolerance", type=float,
                        help="gradients, relative to each parameter's largest reference gradient "
                             "(default 0.1 in float32, 1e-6 with --double)")
    parser.add_argument("--stats-tolerance", type=float,
                        help="BatchNorm running statistics, absolute (default: --tolerance)")
    parser.add_argument("--double", action="store_true", help="run both networks in float64")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(torch.get_num_threads())
    rows = [compare(args.reference_dir, v, args.batch, args.seed,
                    torch.float64 if args.double else torch.float32) for v in ("supervised", "weak")]
    print(f"torch {torch.__version__}, {'float64' if args.double else 'float32'}, batch {args.batch}, "
          f"2048 points, seed {args.seed}")
    print("| network | pool scores > 0 | max |out| | eval max abs diff | train max abs diff "
          "| running stats max abs diff | grad max rel diff (parameter) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['positive_pool_scores']:.1%} | {r['output_scale']:.3f} "
              f"| {r['eval_max_abs_diff']:.2e} | {r['train_max_abs_diff']:.2e} "
              f"| {r['running_stats_max_abs_diff']:.2e} | {r['grad_max_rel_diff']:.2e} ({r['grad_worst_parameter']}) |")
    for r in rows:
        print(f"{r['variant']}: gradients zero in exact arithmetic (not compared): {', '.join(r['grad_skipped_zero'])}")
    losses = compare_losses(args.reference_dir, args.seed)
    print("\n| reference-code loss | theirs | ours | abs diff |\n|---|---|---|---|")
    for name, a, b in losses:
        print(f"| {name} | {a:.8g} | {b:.8g} | {abs(a - b):.2e} |")
    if args.json:
        args.json.write_text(json.dumps({"networks": rows, "losses": losses}, indent=2))
    grad_tolerance = args.grad_tolerance if args.grad_tolerance is not None else (1e-6 if args.double else 0.1)
    stats_tolerance = args.stats_tolerance if args.stats_tolerance is not None else args.tolerance
    bad = gate_failures(rows, losses, args.tolerance, grad_tolerance, stats_tolerance)
    for line in bad:
        print(f"FAIL: {line}")
    if bad:
        return 1
    print(f"OK: outputs and losses within {args.tolerance}, running statistics within "
          f"{stats_tolerance}, gradients within {grad_tolerance} (relative)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
