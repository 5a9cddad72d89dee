"""Lighting that differs from the renderer's: gain, colour and a ramp across the image."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .common import pixel_centres, uniform


@dataclass
class Lighting:
    """Light that differs from the renderer's: an intensity gain, a colour gain per channel,
    and a linear ramp across the image along a random direction (light from one side),
    ``image * gain * colour * (1 + ramp)``, clipped to [0, 1]. It lights the image as it is
    when it runs: first in :func:`realism_transforms`, that is the object on black, its
    antialiased rim included (a rim pixel is the object's colour times its coverage, so it
    takes the same light).

    Attributes:
        gain: intensity range. colour: per-channel gain range. ramp: the ramp's amplitude
            (its value runs from -ramp to +ramp across the image).
    """

    gain: tuple[float, float] = (0.6, 1.4)
    colour: tuple[float, float] = (0.85, 1.15)
    ramp: float = 0.4

    def draw(self, n: int, generator: torch.Generator) -> dict:
        """The random numbers of n samples: ``gain`` (n,), ``colour`` (n, 3), ``angle`` (n,)."""
        return {"gain": uniform(self.gain, (n,), generator),
                "colour": uniform(self.colour, (n, 3), generator),
                "angle": uniform((0, 2 * math.pi), (n,), generator)}

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img = batch["image"]
        n, _, size, _ = img.shape
        drawn = self.draw(n, generator)
        gain, colour = drawn["gain"].view(n, 1, 1, 1), drawn["colour"].view(n, 3, 1, 1)
        angle = drawn["angle"].view(n, 1, 1, 1)
        coords = torch.linspace(-1, 1, size)
        yy, xx = torch.meshgrid(coords, coords, indexing="ij")
        ramp = self.ramp * (xx * torch.cos(angle) + yy * torch.sin(angle)) / math.sqrt(2)
        field = (gain * colour * (1 + ramp)).to(img.device)
        return {**batch, "image": field.mul_(img).clamp_(0, 1)}

    def slopes(self, drawn: dict, b: int) -> tuple[list, float, float]:
        """Sample b's light as gains (3 floats) and the ramp's slopes along rows and columns:
        channel c's field at pixel (y, x) is ``gains[c] (1 + rows coords[y] + columns
        coords[x])``, coords the pixel centres from -1 to 1 (``drawn``: :meth:`draw`'s, as
        numpy)."""
        slope, angle = self.ramp / math.sqrt(2), float(drawn["angle"][b])
        gains = (drawn["gain"][b] * drawn["colour"][b]).tolist()  # float32 products
        return gains, slope * math.sin(angle), slope * math.cos(angle)

    def paint(self, image: np.ndarray, sil: np.ndarray, box, drawn: dict, b: int) -> None:
        """Sample b's light on ``image`` (3, S, S) uint8 in place; ``box`` (x, y, w, h): where
        the image is not 0 (None: anywhere), the only part computed (``sil`` unused;
        ``drawn``: :meth:`draw`'s, as numpy). :class:`PairRealism` lights the usual case (the
        object on black, first) in its compiled composition instead."""
        size = image.shape[-1]
        x0, y0, w, h = box if box is not None else (0, 0, size, size)
        if not w or not h:
            return
        gains, rows, columns = self.slopes(drawn, b)
        coords = pixel_centres(size)
        # 1 + ramp, a plane (float32: Python floats are weak)
        field = (1 + rows * coords[y0:y0 + h])[:, None] + columns * coords[x0:x0 + w]
        for c, gain in enumerate(gains):
            plane = image[c, y0:y0 + h, x0:x0 + w]
            cv2.multiply(plane, field, dst=plane, scale=gain, dtype=cv2.CV_8U)  # rounds, saturates
