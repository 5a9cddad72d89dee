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
AMP, validation, logging and checkpoints. Runs are put together by :mod:`xmfnet.run`.

Under ``torchrun`` every rank must build a :class:`Trainer` and iterate over its own
shard with the same number of batches; only rank 0 writes files.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import json
import os
import random
import time
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from .checkpoints import atomic_torch_save
from .config import TrainConfig, XMFnetConfig, _tupled
from .distributed import (
    DistContext,
    all_reduce_sum,
    barrier,
    broadcast_buffers,
    broadcast_object,
    gather_lists,
    init_distributed,
)
from .nn import XMFnet, reference_init_
from .objectives import Batch, Mixup, Objectives, Resample
from .plot import plot_training_curves

DataSource = Iterable[Batch] | Callable[[int], Iterable[Batch]]

CHECKPOINT_VERSION = 1


class ResumeMismatch(ValueError):
    """A checkpoint written by a run with another network or other options."""


def config_differences(saved: dict[str, Any], now: dict[str, Any], skip: tuple[str, ...] = ()) -> list[str]:
    """``"field: saved -> now"`` for every field of ``now`` whose value differs from ``saved``'s
    (a config's ``to_dict``; lists read back from a file compare equal to tuples)."""
    return [f"{k}: {saved.get(k)!r} -> {v!r}" for k, v in now.items() if k not in skip and _tupled(saved.get(k)) != v]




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


class Trainer:
    """Owns model, optimizer, LR schedule, AMP scaler, augmentation RNG and counters.

    Args:
        model_config: architecture (``xmfnet.config.get_config(...)``).
        train_config: hyper-parameters; ``mode="weak"`` needs ``resample`` and ``mixup``.
        out_dir: where rank 0 writes ``metrics.jsonl``, ``curves.png`` and
            ``checkpoints/``; None writes nothing.
        resample, mixup: weak-mode augmentations (``xmfnet.objectives``).
        device: override the device (default: ``cuda:LOCAL_RANK`` if available, else CPU).
        progress: show a tqdm bar on rank 0.

    Attributes:
        model: the bare :class:`XMFnet` (unwrapped; what checkpoints store).
        epoch: completed epochs; step: optimizer steps taken; batch_in_epoch: batches of
            the current epoch (pass) already consumed (non-zero only after a mid-epoch stop);
            pass_in_epoch: 0, or 1 in the L_I pass of ``weak_schedule="passes"``.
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
        # The running epoch's loss sums and step counts (0-d device tensors once a step adds to
        # them; weak-mode terms exist on every other step) and its seconds before this process.
        # A checkpoint holds them summed over ranks, so an epoch split by a resume still reports
        # the means of all its steps.
        self._epoch_sums: dict[str, Any] = defaultdict(float)
        self._epoch_counts: dict[str, int] = defaultdict(int)
        self._epoch_seconds = 0.0
        self._epoch_started: float | None = None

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
        return 2 if self.config.mode == "weak" and self.config.weak_schedule == "passes" else 1

    @property
    def data_epoch(self) -> int:
        """The epoch the data source is asked for: the epoch, or with two passes per epoch,
        2 x epoch + pass (each pass its own shuffle)."""
        return self.epoch * self.passes_per_epoch + self.pass_in_epoch

    def phase(self, step: int | None = None) -> str:
        """Loss used at a step: "supervised", or in weak mode "pc" / "image": by step parity
        (even / odd) with ``weak_schedule="alternate"``, by the current pass with "passes"."""
        if self.config.mode == "supervised":
            return "supervised"
        if self.config.weak_steps == "pc":  # the ablation without L_I: same step count, all L_PC
            return "pc"
        if self.passes_per_epoch == 2:
            return "pc" if self.pass_in_epoch == 0 else "image"
        return "pc" if (self.step if step is None else step) % 2 == 0 else "image"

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
        eval_every: int = 1,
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
                every ``eval_every`` epochs; its mean CD / F-score go to the metrics log.

        Returns:
            The last finished epoch's mean losses (empty if none finished).
        """
        epochs = self.config.epochs if epochs is None else epochs
        summary: dict[str, float] = {}
        while self.epoch < epochs:
            if max_steps is not None and self.step >= max_steps:
                return summary
            sums, counts = self._epoch_sums, self._epoch_counts
            self._epoch_started = time.perf_counter()
            while self.pass_in_epoch < self.passes_per_epoch:
                batches = data(self.data_epoch) if callable(data) else data
                total = len(batches) + getattr(batches, "start_step", 0) if hasattr(batches, "__len__") else None
                desc = f"epoch {self.epoch + 1}/{epochs}" + (f" {self.phase()} pass" if self.passes_per_epoch > 1 else "")
                bar = tqdm(total=total, initial=self.batch_in_epoch, desc=desc,
                           disable=not (self.progress and self.ctx.is_main), dynamic_ncols=True, leave=False)
                t_prev = time.perf_counter()
                # A loader that resumes mid-epoch by itself (vipcdata's, after set_epoch(epoch,
                # step)) says so with start_step; anything else is skipped through here.
                for i, batch in enumerate(batches, start=getattr(batches, "start_step", 0)):
                    if i < self.batch_in_epoch:  # resuming mid-epoch: skip what was consumed
                        continue
                    logs = self.train_step_tensors(batch)
                    now = time.perf_counter()
                    # throughput over all ranks, data loading included
                    rate = batch["partial"].shape[0] * self.ctx.world_size / max(now - t_prev, 1e-9)
                    t_prev = now
                    self.batch_in_epoch = i + 1
                    for k, v in logs.items():  # summed on the device: no sync per step
                        sums[k] = sums[k] + v.double()
                        counts[k] += 1
                    bar.update(1)
                    if self.step % self.config.log_every == 0:  # the only steps that read losses
                        values = {k: v.item() for k, v in logs.items()}
                        bar.set_postfix(loss=f"{values['loss']:.4f}", samples_s=f"{rate:.1f}")
                        self._log({"kind": "step", "epoch": self.epoch + 1, "step": self.step,
                                   "phase": self.phase(self.step - 1), "lr": self.lr, "samples_per_s": rate,
                                   **values})
                    # A stop on the epoch's last batch comes after the epoch's record and checkpoint.
                    epoch_ends = (total is not None and self.batch_in_epoch == total
                                  and self.pass_in_epoch == self.passes_per_epoch - 1)
                    if max_steps is not None and self.step >= max_steps and not epoch_ends:
                        bar.close()
                        self._epoch_seconds, self._epoch_started = self._seconds_in_epoch(), None
                        self.save_checkpoint()
                        return summary
                    if self.config.checkpoint_every and self.step % self.config.checkpoint_every == 0:
                        self.save_checkpoint()  # every rank reaches the same step: collective
                bar.close()
                self._log_skipped(batches)
                self.pass_in_epoch += 1
                self.batch_in_epoch = 0
            self.pass_in_epoch = 0
            with warnings.catch_warnings():
                # A run resumed at the end of an epoch steps the schedule before any optimizer
                # step of this process: correct here, though torch warns about it.
                warnings.filterwarnings("ignore", message="Detected call of `lr_scheduler.step")
                self.scheduler.step()
            self.epoch += 1
            totals, steps = self._epoch_totals()
            means = {k: v / steps[k] for k, v in totals.items() if steps[k]}
            summary = means
            record = {"kind": "epoch", "epoch": self.epoch, "step": self.step, "lr": self.lr,
                      "epoch_time_s": self._seconds_in_epoch(), **means}
            self._epoch_sums, self._epoch_counts = defaultdict(float), defaultdict(int)
            self._epoch_seconds, self._epoch_started = 0.0, None
            if val_data is not None and eval_every > 0 and self.epoch % eval_every == 0:
                record.update(self._validate(val_data))
            self._log(record)
            self.save_checkpoint(numbered=self.epoch % self.config.save_every == 0 or self.epoch == epochs)
            if self.ctx.is_main and self.out_dir is not None:
                plot_training_curves(self.metrics_path, self.out_dir / "curves.png")
        return summary

    def _validate(self, val_data: DataSource) -> dict[str, float]:
        """Every rank scores its share of the validation data (a ``once`` stream gives each
        pair to exactly one rank) with rank 0's BatchNorm statistics, so the result is that of
        the checkpoint saved next; the per-pair results are gathered and summarised together."""
        from .evaluate import EvalReport, evaluate_model

        data = val_data(self.epoch) if callable(val_data) else val_data
        broadcast_buffers(self.model, self.ctx)  # every rank evaluates rank 0's (saved) model
        # The baseline is the same every epoch, and the curves do not show it.
        report = evaluate_model(self.model, data, device=self.device, baseline=False)
        self._log_skipped(data, "val", self.epoch)
        samples = gather_lists(report.samples, self.ctx)
        mean = EvalReport(samples, report.threshold).summary()["mean"]
        return {"val_cd": mean["cd"], "val_fscore": mean["fscore"], "val_pairs": len(samples)}

    def _log_skipped(self, batches: Any, data: str = "train", epoch: int | None = None) -> None:
        """Shards the loader skipped (a vipcdata stream's ``drain_skipped``: corrupt, truncated
        or missing, with the pairs lost), gathered over ranks, as ``kind="skipped_shard"``
        records in ``metrics.jsonl``."""
        drain = getattr(batches, "drain_skipped", None)
        if drain is None:
            return
        for event in gather_lists(drain(), self.ctx):
            self._log({**event, "kind": "skipped_shard", "data": data,
                       "epoch": self.epoch + 1 if epoch is None else epoch, "step": self.step})

    # ------------------------------------------------------------------ files

    @property
    def metrics_path(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / "metrics.jsonl"

    @property
    def checkpoint_dir(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / "checkpoints"

    def _log(self, record: dict[str, Any]) -> None:
        if not self.ctx.is_main or self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def _epoch_totals(self) -> tuple[dict[str, float], dict[str, float]]:
        """The running epoch's loss sums and step counts over all ranks (collective under DDP)."""
        return (all_reduce_sum({k: float(v) for k, v in self._epoch_sums.items()}, self.ctx),
                all_reduce_sum({k: float(self._epoch_counts[k]) for k in self._epoch_sums}, self.ctx))

    def _seconds_in_epoch(self) -> float:
        started = self._epoch_started
        return self._epoch_seconds + (0.0 if started is None else time.perf_counter() - started)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume, as plain containers (``weights_only``-loadable).

        Collective under DDP: every rank must call it (the augmentation RNG states of
        all ranks are gathered).
        """
        gen_state = self.generator.get_state()
        if self.ctx.distributed:
            states: list[Any] = [None] * self.ctx.world_size
            dist.all_gather_object(states, gen_state)
        else:
            states = [gen_state]
        sums, counts = self._epoch_totals()
        return {
            "version": CHECKPOINT_VERSION,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "batch_in_epoch": self.batch_in_epoch,
            "pass_in_epoch": self.pass_in_epoch,
            "epoch_progress": {"sums": sums, "counts": counts, "seconds": self._seconds_in_epoch()},
            "model_config": self.model_config.to_dict(),
            "train_config": self.config.to_dict(),
            "world_size": self.ctx.world_size,
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
                "python": random.getstate(),
                "augment": states,
            },
        }

    def save_checkpoint(self, path: str | os.PathLike | None = None, numbered: bool = False) -> Path | None:
        """Write ``checkpoints/last.pt`` (and ``epoch_XXXX.pt`` if ``numbered``) atomically
        from rank 0, or to ``path``. Collective under DDP. Returns the path on rank 0."""
        state = self.state_dict()
        target = None
        if self.ctx.is_main and (path is not None or self.out_dir is not None):
            target = Path(path) if path is not None else self.checkpoint_dir / "last.pt"
            atomic_torch_save(state, target)
            if numbered and path is None:
                atomic_torch_save(state, self.checkpoint_dir / f"epoch_{self.epoch:04d}.pt")
        barrier(self.ctx)
        return target

    def resume_differences(self, ckpt: dict[str, Any]) -> tuple[list[str], list[str]]:
        """How a checkpoint's run differs from this trainer: (network differences, which no
        resume can bridge; option differences, which ``allow_changes`` accepts), each a list of
        ``"field: checkpoint -> now"``. ``epochs`` (the target a resumed run may extend) and the
        logging / saving cadence are not compared."""
        # A field the checkpoint lacks was added to the config after it was written: the
        # checkpoint's run had its default, so a long run resumes across such additions.
        network = config_differences({**XMFnetConfig().to_dict(), **ckpt["model_config"]},
                                     self.model_config.to_dict())
        options = config_differences(TrainConfig.stored(ckpt["train_config"]), self.config.to_dict(),
                                     skip=("epochs", "log_every", "save_every", "checkpoint_every"))
        if ckpt.get("world_size", 1) != self.ctx.world_size:
            options.append(f"world_size: {ckpt.get('world_size', 1)} -> {self.ctx.world_size}")
        return network, options

    def checkpoint_exists(self, path: str | os.PathLike) -> bool:
        """Whether ``path`` exists on rank 0, on every rank (collective under DDP).

        Only rank 0 writes checkpoints, so with ``out_dir`` on node-local disk the other
        nodes have none: each rank looking for itself would split the ranks into resuming and
        fresh ones (a hang in mismatched collectives). Rank 0's answer is everyone's.
        """
        return bool(broadcast_object(Path(path).exists() if self.ctx.is_main else None, self.ctx))

    def read_resume_state(self, path: str | os.PathLike) -> dict[str, Any]:
        """The checkpoint dict at ``path``, read by rank 0 alone and broadcast to every rank
        (collective under DDP; other ranks never open the file, which their node may lack).

        Raises:
            CheckpointError (``xmfnet.checkpoints``) on every rank when rank 0 cannot read it.
        """
        from .checkpoints import CheckpointError, read_checkpoint

        payload: tuple[str, Any] | None = None
        if self.ctx.is_main:
            try:
                payload = ("ok", read_checkpoint(path))
            except CheckpointError as e:
                payload = ("error", str(e))
        kind, value = broadcast_object(payload, self.ctx)
        if kind == "error":
            raise CheckpointError(value)
        return value

    def load_checkpoint(self, path: str | os.PathLike, allow_changes: bool = False) -> list[str]:
        """Restore a :meth:`save_checkpoint` file (``torch.load(weights_only=True)``).

        Collective under DDP: rank 0 reads the file and broadcasts its contents (model,
        optimizer, schedule, counters, every rank's RNG states), so all ranks restore the same
        state whether or not their node has the file, and all raise the same error if any.

        The network must be this trainer's. Other options (learning rate and schedule, mode,
        batch size, losses, AMP, seed, world size) must match too unless ``allow_changes``:
        then this trainer's values apply from the checkpoint's step on (the learning rate is
        re-derived from the new lr, milestones and gamma at the current epoch) and the changes
        are recorded in ``metrics.jsonl`` as a ``kind="override"`` record. Metrics records
        written after the checkpoint's step (by a run that was killed later) are dropped from
        ``metrics.jsonl`` so the log continues cleanly.

        Returns:
            The accepted option differences (empty unless ``allow_changes``).
        Raises:
            ResumeMismatch listing every difference.
        """
        ckpt = self.read_resume_state(path)
        network, options = self.resume_differences(ckpt)
        if network or (options and not allow_changes):
            what = "another network" if network else "other options"
            hint = "" if network else " (pass --allow-changes to continue with the new options)"
            raise ResumeMismatch(f"{path} was written with {what}{hint}: " + "; ".join(network + options))
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        if TrainConfig.from_dict(ckpt["train_config"]).amp == self.config.amp:
            self.scaler.load_state_dict(ckpt["scaler"])
        if options:
            self._apply_schedule(ckpt["epoch"])
        self.epoch, self.step, self.batch_in_epoch = ckpt["epoch"], ckpt["step"], ckpt["batch_in_epoch"]
        self.pass_in_epoch = ckpt.get("pass_in_epoch", 0)
        # Rank 0 carries the ranks' sums so far; the others start the same keys at zero, so
        # every rank reduces the same terms at the epoch's end. (Older checkpoints have none:
        # their resumed epochs average the steps after the resume.)
        progress = ckpt.get("epoch_progress", {"sums": {}, "counts": {}, "seconds": 0.0})
        keep = 1.0 if self.ctx.is_main else 0.0
        self._epoch_sums = defaultdict(float, {k: keep * v for k, v in progress["sums"].items()})
        self._epoch_counts = defaultdict(int, {k: int(keep * c) for k, c in progress["counts"].items()})
        self._epoch_seconds, self._epoch_started = progress["seconds"], None
        rng = ckpt["rng"]
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"][: torch.cuda.device_count()])
        random.setstate(rng["python"])
        if self.ctx.rank < len(rng["augment"]):
            self.generator.set_state(rng["augment"][self.ctx.rank])
        if self.ctx.is_main and self.metrics_path is not None and self.metrics_path.exists():
            lines = self.metrics_path.read_text().splitlines()
            kept = [ln for ln in lines if ln.strip() and json.loads(ln).get("step", 0) <= self.step]
            self.metrics_path.write_text("".join(ln + "\n" for ln in kept))
        if options:
            self._log({"kind": "override", "epoch": self.epoch, "step": self.step, "changes": options})
        barrier(self.ctx)
        return options

    def _apply_schedule(self, epoch: int) -> None:
        """Put this config's lr, weight decay, milestones and gamma on the restored optimizer
        and scheduler, with the learning rate MultiStepLR gives at ``epoch``."""
        cfg = self.config
        self.scheduler.milestones = collections.Counter(cfg.milestones)
        self.scheduler.gamma = cfg.gamma
        self.scheduler.base_lrs = [cfg.lr for _ in self.optimizer.param_groups]
        lr = cfg.lr * cfg.gamma ** bisect.bisect_right(sorted(cfg.milestones), epoch)
        for group in self.optimizer.param_groups:
            group["lr"], group["initial_lr"], group["weight_decay"] = lr, cfg.lr, cfg.weight_decay
        self.scheduler._last_lr = [lr for _ in self.optimizer.param_groups]

    def init_from(self, path: str | os.PathLike) -> dict[str, Any]:
        """Start from the weights of a checkpoint, ours or the authors' (detected), keeping
        this trainer's fresh optimizer, schedule and counters (fine-tuning).

        The checkpoint's network must be this trainer's (same config). Returns the
        checkpoint's info (``xmfnet.checkpoints.load_any``).
        """
        from .checkpoints import CheckpointError, load_any

        config, state, info = load_any(path)
        if config != self.model_config:
            diff = config_differences(config.to_dict(), self.model_config.to_dict())
            raise CheckpointError(f"{path}: holds another network than the one being trained "
                                  f"(checkpoint -> now: {'; '.join(diff)})")
        self.model.load_state_dict(state, strict=True)
        return info

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, out_dir: str | os.PathLike | None = None, **kwargs: Any) -> Trainer:
        """Rebuild a trainer from the configs stored in a checkpoint and restore its state.

        ``kwargs`` go to the constructor (resample, mixup, device, progress).
        """
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        trainer = cls(XMFnetConfig.from_dict(ckpt["model_config"]), TrainConfig.from_dict(ckpt["train_config"]),
                      out_dir, **kwargs)
        trainer.load_checkpoint(path)
        return trainer

