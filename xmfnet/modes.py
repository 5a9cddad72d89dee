"""The training modes: what each mode's network makes and which objective trains it.

The code asks a mode's object (``MODES[name]``, ``TrainConfig.training_mode``) instead of comparing
mode names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


class WeakOptions(Protocol):
    """The options a mode's schedule reads (``xmfnet.config.TrainConfig`` has them)."""

    weak_schedule: str
    weak_steps: str

# The weak mode's spelling on the command line before the rename ("xmfnet train --mode weakly"):
# model cards, recorded commands and runs started before it still carry it.
_FORMER_MODE_NAMES = {"weakly": "weak"}


def canonical_mode(name: str) -> str:
    """A training mode as one of ``MODES``: the former spelling "weakly" (commands, cards and
    configs written before the rename) reads as "weak"; any other name is returned as given."""
    return _FORMER_MODE_NAMES.get(name, name)


@dataclass(frozen=True)
class TrainingMode:
    """A training mode: what its network makes and which objective trains it. The code asks this
    object (``MODES[name]``, ``TrainConfig.training_mode``) instead of comparing mode names.

    name: its key in ``MODES`` (``TrainConfig.mode``).
    network_suffix: the preset it trains, from a preset's name: "" the preset itself (the decoder's
        points plus FPS(partial)'s ``keep_points``), "-weak" the weakly supervised network of the
        same size (8 fusion blocks; the decoder makes every point, ``keep_points=0``).
    supervised: its objective is the L1 Chamfer to the complete GT (``Objectives.supervised``);
        else the weak mode's L_PC / L_I steps (paper section 3.2), which never read the GT: they
        train on resampled and mixed partials (the ``resample`` and ``mixup`` augmentations) and
        render silhouettes through the image view's camera.
    """

    name: str
    network_suffix: str
    supervised: bool

    @property
    def augments(self) -> bool:
        """Its steps need the ``resample`` and ``mixup`` augmentations."""
        return not self.supervised

    @property
    def uses_cameras(self) -> bool:
        """Its objective renders the prediction through the view's camera (silhouettes, K, R, t)."""
        return not self.supervised

    def preset(self, name: str) -> str:
        """The preset of the network this mode trains for preset ``name``: "paper" -> "paper-weak"
        in the weak mode; a preset already of this mode's network maps to itself."""
        return name if name.endswith(self.network_suffix) else name + self.network_suffix

    def passes(self, config: WeakOptions) -> int:
        """Passes over the data per epoch: 2 for the weak mode's ``weak_schedule="passes"`` (an
        L_PC pass, then an L_I pass), else 1."""
        return 1 if self.supervised or config.weak_schedule != "passes" else 2

    def phase(self, config: WeakOptions, step: int, pass_in_epoch: int) -> str:
        """The loss of optimizer step ``step`` (0-based) in pass ``pass_in_epoch``: "supervised",
        or in the weak mode "pc" (L_PC) / "image" (L_I): by step parity (even / odd) with
        ``weak_schedule="alternate"``, by the pass with "passes"; every step "pc" with
        ``weak_steps="pc"`` (the ablation without L_I: same step count)."""
        if self.supervised:
            return "supervised"
        if config.weak_steps == "pc":
            return "pc"
        if self.passes(config) == 2:
            return "pc" if pass_in_epoch == 0 else "image"
        return "pc" if step % 2 == 0 else "image"


MODES: dict[str, TrainingMode] = {
    "supervised": TrainingMode("supervised", network_suffix="", supervised=True),
    "weak": TrainingMode("weak", network_suffix="-weak", supervised=False),
}


def training_mode(name: str) -> TrainingMode:
    """``MODES[name]``, the former spelling "weakly" too (:func:`canonical_mode`).

    Raises:
        ValueError: for another name.
    """
    mode = MODES.get(canonical_mode(name))
    if mode is None:
        raise ValueError(f"mode must be one of {tuple(MODES)}, got {name!r}")
    return mode
