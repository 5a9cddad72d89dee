"""Calibration error: the cameras the rendering loss uses, perturbed."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class CalibrationError:
    """Camera errors for the rendering loss: relative focal error, principal point shift,
    rotation about a random axis, translation; each N(0, sigma) per sample. The network's
    inputs are unchanged; the cameras ``K, R, t`` the loss renders with are not the true ones.

    Attributes:
        focal_sigma: relative (0.02: 2% focal length error).
        principal_sigma_px: pixels. rotation_sigma_deg: degrees. translation_sigma: object
            units (radius 1).
    """

    focal_sigma: float = 0.02
    principal_sigma_px: float = 2.0
    rotation_sigma_deg: float = 1.0
    translation_sigma: float = 0.02

    def draw(self, n: int, generator: torch.Generator) -> dict:
        """Standard normal draws of n samples: ``focal`` (n,), ``principal`` (n, 2), ``axis``
        (n, 3), ``angle`` (n,), ``shift`` (n, 3)."""
        names = (("focal", (n,)), ("principal", (n, 2)), ("axis", (n, 3)), ("angle", (n,)),
                 ("shift", (n, 3)))
        return {k: torch.randn(shape, generator=generator) for k, shape in names}

    def perturb(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, drawn: dict):
        """(B, 3, 3), (B, 3, 3), (B, 3) float32 cameras -> new ones with :meth:`draw`'s errors
        (``drawn`` as numpy). Numpy: on 3 x 3 matrices torch's per-call overhead is most of
        the work (docs/BENCHMARKS.md)."""
        K = K.copy()
        f = 1 + np.float32(self.focal_sigma) * drawn["focal"]
        K[:, 0, 0] *= f
        K[:, 1, 1] *= f
        K[:, :2, 2] += np.float32(self.principal_sigma_px) * drawn["principal"]
        axis = drawn["axis"] / np.linalg.norm(drawn["axis"], axis=1, keepdims=True)
        dR = _axis_angle(axis, drawn["angle"] * np.float32(math.radians(self.rotation_sigma_deg)))
        return K, dR.astype(R.dtype) @ R, t + np.float32(self.translation_sigma) * drawn["shift"]

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        drawn = {k: v.numpy() for k, v in self.draw(len(batch["K"]), generator).items()}
        cams = self.perturb(*(batch[k].cpu().numpy() for k in "KRt"), drawn)
        return {**batch, **{k: torch.from_numpy(c).to(batch[k].device) for k, c in zip("KRt", cams)}}


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 3) unit axes, (n,) angles -> (n, 3, 3) rotations (Rodrigues)."""
    x, y, z = axis.T
    zero = np.zeros_like(x)
    cross = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], 1).reshape(-1, 3, 3)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3, dtype=axis.dtype) + s * cross + (1 - c) * cross @ cross
