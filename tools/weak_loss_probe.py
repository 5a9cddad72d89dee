"""What each weakly supervised loss term pulls a cloud toward, on real pairs where the answer is known.

Usage: python tools/weak_loss_probe.py --shards SHARDS_DIR [--split test] [--pairs 8] [--steps 200]
       [--recipe paper] [--image-size 64] [--points 2048]

No network: the prediction is a free (B, N, 3) cloud. For each term of the weak mode's losses
(L_PC's weighted Chamfer to the pseudo-GT, L_I's DCD to the pseudo-GT and its rendering loss
against the image view's silhouette), with the recipe's settings:

* its value at candidate clouds: the GT (the answer), the partial (the pseudo-GT itself),
  the GT with Gaussian noise (diffuse clouds), the partial plus points spread over the unit
  ball;
* where it moves a cloud: Adam on the free points from the GT and from the partial, the term
  alone or L_PC + L_I summed, with the CD / F-score to the GT along the way. A term that moves
  the GT away from itself, or that cannot move the partial toward the GT where its view gives
  it the information, is where a weak model's clouds go wrong.

Pairs are drawn with the loaders' ``random`` policy (image view != partial view in general), so the
silhouette holds information about the hidden side.
"""

from __future__ import annotations

import argparse

import torch

from vipcdata.loaders import StreamConfig
from vipcdata.pairs import PairConfig
from vipcdata.streaming.source import open_stream
from xmfnet.config import RECIPES
from xmfnet.losses import density_aware_chamfer, rendering_loss, rendering_loss_mse, weighted_chamfer
from xmfnet.metrics import completion_metrics
from xmfnet.render import render_silhouette


def terms(cfg, batch):
    """name -> f(cloud (B, N, 3)) -> () float, the weak losses with ``cfg``'s settings."""
    pseudo = batch["partial"]
    sil, K, R, t = batch["silhouette"], batch["K"], batch["R"], batch["t"]
    size = tuple(sil.shape[-2:])

    def wcd(p):
        return weighted_chamfer(p, pseudo, cfg.beta, cfg.wcd_squared)

    def dcd(p):
        return density_aware_chamfer(p, pseudo, cfg.dcd_alpha, cfg.dcd_squared, cfg.dcd_count_power,
                                     cfg.dcd_target_weight, cfg.dcd_size_factor, cfg.dcd_count_eps)

    def render(p):
        r = render_silhouette(p, K, R, t, size, cfg.render_radius, profile=cfg.render_profile,
                              points_per_pixel=cfg.render_points_per_pixel, value=cfg.render_value)
        if cfg.render_error == "mse":
            return rendering_loss_mse(r, sil, cfg.render_eps, cfg.render_log_threshold)
        return rendering_loss(r, sil, cfg.render_eps, cfg.log_sigma, cfg.edge_band)

    def weak(p):  # both steps' losses at once: L_PC + L_I
        return wcd(p) + dcd(p) + cfg.render_lambda * render(p)

    return {"wcd (L_PC)": wcd, "dcd (L_I)": dcd, "render (L_I, x1)": render,
            "lambda*render": lambda p: cfg.render_lambda * render(p), "L_PC + L_I": weak}


def score(cloud, gt):
    m = completion_metrics(cloud, gt)
    return m["cd"].mean().item(), m["fscore"].mean().item()


def resized(cloud: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    idx = torch.randint(cloud.shape[1], (cloud.shape[0], n), generator=g)
    return torch.gather(cloud, 1, idx[..., None].expand(-1, -1, 3))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=0.005)
    ap.add_argument("--recipe", default="paper", choices=sorted(RECIPES))
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--points", type=int, default=2048)
    args = ap.parse_args()
    cfg = RECIPES[args.recipe].train_config("weak")
    stream = open_stream(args.shards, args.split, StreamConfig(
        batch_size=args.pairs, mode="once", shuffle=True, seed=0,
        pairs=PairConfig(policy="random", points=args.points, image_size=args.image_size)))
    batch = next(iter(stream))
    gt, partial = batch["gt"], batch["partial"]
    g = torch.Generator().manual_seed(0)
    n = gt.shape[1]
    ball = torch.randn(gt.shape[0], n // 2, 3, generator=g)
    ball = ball / ball.norm(dim=-1, keepdim=True) * torch.rand(gt.shape[0], n // 2, 1, generator=g) ** (1 / 3)
    candidates = {
        "GT": gt,
        "partial": resized(partial, n, g),
        "GT + N(0, 0.02)": gt + 0.02 * torch.randn(gt.shape, generator=g),
        "GT + N(0, 0.05)": gt + 0.05 * torch.randn(gt.shape, generator=g),
        "partial + ball": torch.cat([resized(partial, n - n // 2, g), ball], 1),
    }
    fns = terms(cfg, batch)
    print(f"recipe {args.recipe}, {args.pairs} pairs, {n} points, image {args.image_size} px\n")
    print("| cloud | CD x1e3 | F | " + " | ".join(fns) + " |")
    print("|---|---:|---:|" + "---:|" * len(fns))
    for name, c in candidates.items():
        cd, f = score(c, gt)
        vals = " | ".join(f"{fn(c).item():.4f}" for fn in fns.values())
        print(f"| {name} | {cd:.2f} | {f:.3f} | {vals} |")
    print("\nAdam on free points (lr %g): CD x1e3 / F to the GT after 0, %d, %d steps\n"
          % (args.lr, args.steps // 4, args.steps))
    print("| term | from | start | quarter | end |\n|---|---|---:|---:|---:|")
    for tname, fn in fns.items():
        if tname == "lambda*render":
            continue
        for start in ("GT", "partial"):
            p = candidates[start].clone().requires_grad_(True)
            opt = torch.optim.Adam([p], lr=args.lr)
            marks = [score(p.detach(), gt)]
            for step in range(1, args.steps + 1):
                opt.zero_grad()
                fn(p).backward()
                opt.step()
                if step in (args.steps // 4, args.steps):
                    marks.append(score(p.detach(), gt))
            print(f"| {tname} | {start} | " + " | ".join(f"{cd:.2f} / {f:.3f}" for cd, f in marks) + " |")


if __name__ == "__main__":
    main()
