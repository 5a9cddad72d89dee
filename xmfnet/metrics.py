"""Evaluation metrics of the ShapeNet-ViPC protocol (ViPC, XMFnet and later papers).

On unit-sphere-normalised clouds (2048 points each):
    CD x 10^3 = ( mean_i d1_i + mean_j d2_j ) * 1000     (squared distances, not halved)
    F-score@tau = 2 P R / (P + R),  P = mean_i [d1_i < tau],  R = mean_j [d2_j < tau]
with d1 the squared distance from each predicted point to the GT, d2 from each GT point
to the prediction, and tau = 0.001 compared with *squared* distances (a Euclidean
radius of sqrt(0.001) ~ 0.0316).
"""

from __future__ import annotations

import torch

from .ops import nearest_neighbours

CD_SCALE = 1e3
FSCORE_THRESHOLD = 1e-3
# Points of the clouds the protocol scores: the completion's, and the GT's after farthest
# point sampling from index 0 (the release stores 3,500; ``xmfnet.evaluate.protocol_gt``).
PROTOCOL_POINTS = 2048


def completion_metrics(
    pred: torch.Tensor, gt: torch.Tensor, threshold: float = FSCORE_THRESHOLD
) -> dict[str, torch.Tensor]:
    """Per-cloud CD (x 10^3) and F-score.

    Args:
        pred: (B, N, 3) float predicted clouds.
        gt: (B, M, 3) float ground truth.
        threshold: F-score threshold on squared distance.

    Returns:
        {"cd": (B,) float CD x 10^3, "fscore": (B,) float in [0, 1],
         "precision": (B,), "recall": (B,)}; computed in float32 without gradients.
    """
    with torch.no_grad():
        nn = nearest_neighbours(pred.float(), gt.float())
        cd = (nn.dist_xy.mean(1) + nn.dist_yx.mean(1)) * CD_SCALE
        precision = (nn.dist_xy < threshold).float().mean(1)
        recall = (nn.dist_yx < threshold).float().mean(1)
        denom = precision + recall
        fscore = torch.where(denom > 0, 2 * precision * recall / denom.clamp_min(1e-12), torch.zeros_like(denom))
    return {"cd": cd, "fscore": fscore, "precision": precision, "recall": recall}
