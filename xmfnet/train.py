"""Training loop: supervised and weakly supervised XMFnet, single process or DDP.

Data contract: the trainer iterates over batch dicts as produced by the project's
loaders (tensors on the CPU; the trainer moves what it needs to its device)::

    "partial" (B, N, 3) float32      "gt" (B, 2048, 3) float32
    "image" (B, 3, 224, 224) float32 in [0, 1]
    "silhouette" (B, 1, 224, 224) float32 in {0, 1}
    "K" (B, 3, 3), "R" (B, 3, 3), "t" (B, 3) float32: camera of the image view, in the
        frame of the clouds (OpenCV convention, see ``xmfnet.render``)
    "category", "model": list[str]; "view_partial", "view_image": (B,) int64

Supervised mode uses partial, image, gt. Weak mode never reads gt: it uses partial,
image and, for the rendering term, silhouette and K, R, t. The losses of each step are
:mod:`xmfnet.objectives`'; the trainer owns the loop around them: the optimizer, schedule,
AMP, logging and the loop; checkpoints are :mod:`xmfnet.train_state`'s, validation
:mod:`xmfnet.validation`'s. Runs are put together by :mod:`xmfnet.run`.

Under ``torchrun`` every rank must build a :class:`Trainer` and iterate over its own
shard with the same number of batches; only rank 0 writes files.
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from .config import TrainConfig, XMFnetConfig
from .distributed import DistContext, gather_lists, init_distributed
from .nn import XMFnet, reference_init_
from .objectives import Batch, Mixup, Objectives, Resample
from .plot import plot_training_curves
from .train_state import Checkpointing, EpochTally
from .validation import validate

DataSource = Iterable[Batch] | Callable[[int], Iterable[Batch]]


def amp_dtype(amp: str, device: torch.device, capability: tuple[int, int] | None = None) -> torch.dtype | None:
    """The autocast dtype of ``TrainConfig.amp`` on ``device`` (None: full precision).

    ``"auto"`` is bf16 on CUDA devices that compute in it natively (compute capability 8.0 and
    later: A100, H100, RTX 30xx on), and full precision elsewhere: on a V100 or T4 bf16 is
    emulated, slower than fp32; pass "fp16" there for their tensor cores. ``capability`` is the
    device's ``(major, minor)`` (default: asked from CUDA).
    """
    if amp == "auto":
        if device.type != "cuda":
            return None
        major, _ = capability if capability is not None else torch.cuda.get_device_capability(device)
        return torch.bfloat16 if major >= 8 else None
    return {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)


class Trainer(Checkpointing):
    """Owns model, optimizer, LR schedule, AMP scaler, augmentation RNG and counters; its
    checkpoint methods (save, resume, init_from, from_checkpoint) are
    :class:`xmfnet.train_state.Checkpointing`'s.

    Args:
        model_config: architecture (``xmfnet.config.get_config(...)``).
        train_config: hyper-parameters; a mode that ``augments`` (the weak one) needs
            ``resample`` and ``mixup``.
        out_dir: where rank 0 writes ``metrics.jsonl``, ``curves.png`` and
            ``checkpoints/``; None writes nothing.
        resample, mixup: weak-mode augmentations (``xmfnet.objectives``).
        device: override the device (default: ``cuda:LOCAL_RANK`` if available, else CPU).
        progress: show a tqdm bar on rank 0.

    Attributes:
        model: the bare :class:`XMFnet` (unwrapped; what checkpoints store).
        epoch: completed epochs; step: optimizer steps taken; batch_in_epoch: batches of
            the current epoch (pass) already consumed (non-zero only after a mid-epoch stop);
            pass_in_epoch: 0, or 1 in the L_I pass of ``weak_schedule="passes"``; tally: the
            running epoch's losses (``xmfnet.train_state.EpochTally``).
    """

    def __init__(
        self,
        model_config: XMFnetConfig,
        train_config: TrainConfig,
        out_dir: str | os.PathLike | None = None,
        *,
        resample: Resample | None = None,
        mixup: Mixup | None = None,
        device: str | torch.device | None = None,
        progress: bool = True,
    ):
        self.model_config = model_config
        self.config = train_config
        self.ctx: DistContext = init_distributed(device)
        self.device = self.ctx.device
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.progress = progress

        # Same initial weights on every rank, without touching the global RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(train_config.seed)
            self.model = XMFnet(model_config)
            if train_config.init == "reference":
                reference_init_(self.model)
            self.model.to(self.device)
        self.net: torch.nn.Module = self.model
        if self.ctx.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = DistributedDataParallel(self.model, device_ids=ids)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=train_config.lr, weight_decay=train_config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=list(train_config.milestones), gamma=train_config.gamma
        )
        self.amp_dtype = amp_dtype(train_config.amp, self.device)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp_dtype == torch.float16)
        self.generator = torch.Generator().manual_seed(train_config.seed + 1_000_003 * (self.ctx.rank + 1))
        self.objectives = Objectives(train_config, self._predict, self._to, resample, mixup, self.generator)
        self.epoch = 0
        self.step = 0
        self.batch_in_epoch = 0
        self.pass_in_epoch = 0
        self.tally = EpochTally()  # the running epoch's losses and seconds

    # ------------------------------------------------------------------ helpers

    @property
    def lr(self) -> float:
        return self.optimizer.param_groups[0]["lr"]

    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def _to(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(self.device, non_blocking=True)

    def _predict(self, partial: torch.Tensor, image: torch.Tensor | None) -> torch.Tensor:
        img = None if self.model_config.unimodal else self._to(image)
        with self._autocast():
            pred = self.net(self._to(partial), img)
        return pred.float()

    # ------------------------------------------------------------------ steps

    @property
    def passes_per_epoch(self) -> int:
        """2 for the weak mode's ``weak_schedule="passes"`` (an L_PC pass, then an L_I pass)."""
        return self.config.training_mode.passes(self.config)

    @property
    def data_epoch(self) -> int:
        """The epoch the data source is asked for: the epoch, or with two passes per epoch,
        2 x epoch + pass (each pass its own shuffle)."""
        return self.epoch * self.passes_per_epoch + self.pass_in_epoch

    def phase(self, step: int | None = None) -> str:
        """The loss of a step (default: the next) in the current pass (``TrainingMode.phase``)."""
        return self.config.training_mode.phase(self.config, self.step if step is None else step,
                                               self.pass_in_epoch)

    def train_step(self, batch: Batch) -> dict[str, float]:
        """One optimizer step on one batch; returns the scalar losses (this rank's)."""
        return {k: v.item() for k, v in self.train_step_tensors(batch).items()}

    def train_step_tensors(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One optimizer step on one batch; the losses (this rank's) as detached 0-d tensors
        on the device. Nothing in it waits for the device (no host sync) except fp16's loss
        scaler, which checks the gradients for infinities."""
        self.net.train()
        phase = self.phase()
        loss, logs = self.objectives(phase, batch)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if self.config.grad_clip is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step += 1
        logs["loss"] = loss.detach()
        return logs

    def fit(
        self,
        data: DataSource,
        epochs: int | None = None,
        *,
        max_steps: int | None = None,
        val_data: DataSource | None = None,
        val_every: int = 1,
    ) -> dict[str, float]:
        """Train until ``epochs`` epochs are complete (default ``config.epochs``).

        Args:
            data: an iterable of batches re-iterated every epoch, or ``epoch -> iterable``
                (lets the loader reshuffle per epoch / shard per rank).
            epochs: total epochs to reach (counting those already done when resuming).
            max_steps: stop (and checkpoint) once this many optimizer steps are done,
                possibly mid-epoch; a later ``fit`` continues from the same batch. When the
                stop falls on an epoch's last batch, that epoch is recorded first.
            val_data: optional evaluation data (``xmfnet.evaluate.evaluate_model`` on rank 0)
                every ``val_every`` epochs and after the last; its mean CD / F-score go to the
                metrics log.

        Returns:
            The last finished epoch's mean losses (empty if none finished).
        """
        epochs = self.config.epochs if epochs is None else epochs
        summary: dict[str, float] = {}
        while self.epoch < epochs:
            if max_steps is not None and self.step >= max_steps:
                return summary
            self.tally.start()
            while self.pass_in_epoch < self.passes_per_epoch:
                if self._train_pass(data, epochs, max_steps):
                    return summary
                self.pass_in_epoch += 1
                self.batch_in_epoch = 0
            self.pass_in_epoch = 0
            done = self.epoch + 1
            validate_now = val_every > 0 and (done % val_every == 0 or done == epochs)
            summary = self._finish_epoch(epochs, val_data if validate_now else None)
        return summary

    def _train_pass(self, data: DataSource, epochs: int, max_steps: int | None) -> bool:
        """The rest of the current pass over the data; True when ``max_steps`` stopped it before
        the epoch's end (with a checkpoint)."""
        batches = data(self.data_epoch) if callable(data) else data
        total = len(batches) + getattr(batches, "start_step", 0) if hasattr(batches, "__len__") else None
        desc = f"epoch {self.epoch + 1}/{epochs}" + (f" {self.phase()} pass" if self.passes_per_epoch > 1 else "")
        bar = tqdm(total=total, initial=self.batch_in_epoch, desc=desc,
                   disable=not (self.progress and self.ctx.is_main), dynamic_ncols=True, leave=False)
        t_prev = time.perf_counter()
        # A loader that resumes mid-epoch by itself (vipcdata's, after set_epoch(epoch, step))
        # says so with start_step; anything else is skipped through here.
        for i, batch in enumerate(batches, start=getattr(batches, "start_step", 0)):
            if i < self.batch_in_epoch:  # resuming mid-epoch: skip what was consumed
                continue
            logs = self.train_step_tensors(batch)
            now = time.perf_counter()
            # throughput over all ranks, data loading included
            rate = batch["partial"].shape[0] * self.ctx.world_size / max(now - t_prev, 1e-9)
            t_prev = now
            self.batch_in_epoch = i + 1
            self.tally.add(logs)
            bar.update(1)
            if self.step % self.config.log_every == 0:  # the only steps that read losses
                values = {k: v.item() for k, v in logs.items()}
                bar.set_postfix(loss=f"{values['loss']:.4f}", samples_s=f"{rate:.1f}")
                self.log({"kind": "step", "epoch": self.epoch + 1, "step": self.step,
                          "phase": self.phase(self.step - 1), "lr": self.lr, "samples_per_s": rate, **values})
            # A stop on the epoch's last batch comes after the epoch's record and checkpoint.
            epoch_ends = (total is not None and self.batch_in_epoch == total
                          and self.pass_in_epoch == self.passes_per_epoch - 1)
            if max_steps is not None and self.step >= max_steps and not epoch_ends:
                bar.close()
                self.tally.pause()
                self.save_checkpoint()
                return True
            if self.config.checkpoint_every and self.step % self.config.checkpoint_every == 0:
                self.save_checkpoint()  # every rank reaches the same step: collective
        bar.close()
        self.log_skipped(batches)
        return False

    def _finish_epoch(self, epochs: int, val_data: DataSource | None) -> dict[str, float]:
        """Step the schedule, record the epoch (validated on ``val_data`` when given), checkpoint
        it and redraw the curves; returns its mean losses."""
        with warnings.catch_warnings():
            # A run resumed at the end of an epoch steps the schedule before any optimizer
            # step of this process: correct here, though torch warns about it.
            warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
            self.scheduler.step()
        self.epoch += 1
        totals, steps = self.tally.totals(self.ctx)
        means = {k: v / steps[k] for k, v in totals.items() if steps[k]}
        record = {"kind": "epoch", "epoch": self.epoch, "step": self.step, "lr": self.lr,
                  "epoch_time_s": self.tally.seconds(), **means}
        self.tally = EpochTally()
        if val_data is not None:
            data = val_data(self.epoch) if callable(val_data) else val_data
            record.update(validate(self.model, data, self.ctx, self.device))
            self.log_skipped(data, "val", self.epoch)
        self.log(record)
        self.save_checkpoint(numbered=self.epoch % self.config.save_every == 0 or self.epoch == epochs)
        if self.ctx.is_main and self.out_dir is not None:
            plot_training_curves(self.metrics_path, self.out_dir / "curves.png")
        return means

    def log_skipped(self, batches: Any, data: str = "train", epoch: int | None = None) -> None:
        """Shards the loader skipped (a vipcdata stream's ``drain_skipped``: corrupt, truncated
        or missing, with the pairs lost), gathered over ranks, as ``kind="skipped_shard"``
        records in ``metrics.jsonl``."""
        drain = getattr(batches, "drain_skipped", None)
        if drain is None:
            return
        for event in gather_lists(drain(), self.ctx):
            self.log({**event, "kind": "skipped_shard", "data": data,
                       "epoch": self.epoch + 1 if epoch is None else epoch, "step": self.step})
