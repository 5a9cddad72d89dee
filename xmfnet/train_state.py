"""A :class:`~xmfnet.train.Trainer`'s state in checkpoints: written, read back and resumed, and the
weights of another checkpoint started from (:class:`Checkpointing`, the trainer's checkpoint half).

A training checkpoint (``torch.load(weights_only=True)``-loadable plain containers, version
``CHECKPOINT_VERSION``) holds ``model``, ``optimizer``, ``scheduler``, ``scaler``, the counters
``epoch``, ``step``, ``batch_in_epoch``, ``pass_in_epoch``, the running epoch's ``epoch_progress``
(:class:`EpochTally`), ``model_config`` and ``train_config`` (``to_dict``), ``world_size`` and
``rng`` (``torch``, ``cuda``, ``python``, and every rank's ``augment`` generator). Files written
before a field existed (``pass_in_epoch``, ``epoch_progress``, config fields added since) read
with that field's starting value or default.

Under DDP the methods are collective: only rank 0 reads and writes files, and what it read is
broadcast, so ranks on nodes without the file restore the same state.
"""

from __future__ import annotations

import bisect
import collections
import json
import os
import random
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from .checkpoints import CheckpointError, atomic_torch_save, load_any, read_checkpoint
from .config import TrainConfig, XMFnetConfig, _tupled
from .distributed import DistContext, all_reduce_sum, barrier, broadcast_object
from .nn import XMFnet

CHECKPOINT_VERSION = 1
# Options a resumed run may change freely: the target it extends, and the logging / saving cadence.
_FREE_OPTIONS = ("epochs", "log_every", "save_every", "checkpoint_every")


class ResumeMismatch(ValueError):
    """A checkpoint written by a run with another network or other options."""


def config_differences(saved: dict[str, Any], now: dict[str, Any], skip: tuple[str, ...] = ()) -> list[str]:
    """``"field: saved -> now"`` for every field of ``now`` whose value differs from ``saved``'s
    (a config's ``to_dict``; lists read back from a file compare equal to tuples)."""
    return [f"{k}: {saved.get(k)!r} -> {v!r}" for k, v in now.items() if k not in skip and _tupled(saved.get(k)) != v]


class EpochTally:
    """The running epoch's loss sums and step counts (0-d device tensors once a step adds to them:
    summed on the device, no sync per step; weak-mode terms exist on every other step) and its
    seconds. A checkpoint holds them summed over ranks, so an epoch split by a resume still
    reports the means of all its steps."""

    def __init__(self, sums: dict[str, Any] | None = None, counts: dict[str, int] | None = None,
                 seconds: float = 0.0):
        self.sums: dict[str, Any] = defaultdict(float, sums or {})
        self.counts: dict[str, int] = defaultdict(int, counts or {})
        self._seconds, self._started = seconds, None

    def add(self, logs: dict[str, torch.Tensor]) -> None:
        for k, v in logs.items():
            self.sums[k] = self.sums[k] + v.double()
            self.counts[k] += 1

    def start(self) -> None:
        self._started = time.perf_counter()

    def pause(self) -> None:
        self._seconds, self._started = self.seconds(), None

    def seconds(self) -> float:
        """Seconds spent in the epoch, by this process and those before a resume."""
        return self._seconds + (0.0 if self._started is None else time.perf_counter() - self._started)

    def totals(self, ctx: DistContext) -> tuple[dict[str, float], dict[str, float]]:
        """The sums and step counts over all ranks (collective under DDP)."""
        return (all_reduce_sum({k: float(v) for k, v in self.sums.items()}, ctx),
                all_reduce_sum({k: float(self.counts[k]) for k in self.sums}, ctx))

    def state(self, ctx: DistContext) -> dict[str, Any]:
        sums, counts = self.totals(ctx)
        return {"sums": sums, "counts": counts, "seconds": self.seconds()}

    @classmethod
    def restored(cls, state: dict[str, Any], is_main: bool) -> EpochTally:
        """From :meth:`state`: rank 0 carries the ranks' sums so far; the others start the same
        keys at zero, so every rank reduces the same terms at the epoch's end."""
        keep = 1.0 if is_main else 0.0
        return cls({k: keep * v for k, v in state["sums"].items()},
                   {k: int(keep * c) for k, c in state["counts"].items()}, state["seconds"])


class Checkpointing:
    """The checkpoint methods of :class:`xmfnet.train.Trainer` (its base class), over the
    attributes the trainer sets up."""

    model: XMFnet
    model_config: XMFnetConfig
    config: TrainConfig
    ctx: DistContext
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.MultiStepLR
    scaler: torch.amp.GradScaler
    generator: torch.Generator
    epoch: int
    step: int
    batch_in_epoch: int
    pass_in_epoch: int
    tally: EpochTally
    out_dir: Path | None

    @property
    def metrics_path(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / "metrics.jsonl"

    @property
    def checkpoint_dir(self) -> Path | None:
        return None if self.out_dir is None else self.out_dir / "checkpoints"

    def log(self, record: dict[str, Any]) -> None:
        """Append ``record`` to ``metrics.jsonl`` (rank 0, with an ``out_dir``)."""
        if not self.ctx.is_main or self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume, as plain containers (the module docstring). Collective
        under DDP: every rank must call it (the augmentation RNG states of all ranks are gathered)."""
        gen_state = self.generator.get_state()
        if self.ctx.distributed:
            states: list[Any] = [None] * self.ctx.world_size
            dist.all_gather_object(states, gen_state)
        else:
            states = [gen_state]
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
            "epoch_progress": self.tally.state(self.ctx),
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
        """Write ``checkpoints/last.pt`` (and ``epoch_XXXX.pt`` if ``numbered``) atomically from
        rank 0, or to ``path``. Collective under DDP. Returns the path on rank 0."""
        state = self.state_dict()
        target = None
        if self.ctx.is_main and (path is not None or self.out_dir is not None):
            target = Path(path) if path is not None else self.checkpoint_dir / "last.pt"
            atomic_torch_save(state, target)
            if numbered and path is None:
                atomic_torch_save(state, self.checkpoint_dir / f"epoch_{self.epoch:04d}.pt")
        barrier(self.ctx)
        return target

    def checkpoint_exists(self, path: str | os.PathLike) -> bool:
        """Whether ``path`` exists on rank 0, on every rank (collective under DDP).

        Only rank 0 writes checkpoints, so with ``out_dir`` on node-local disk the other nodes
        have none: each rank looking for itself would split the ranks into resuming and fresh ones
        (a hang in mismatched collectives). Rank 0's answer is everyone's.
        """
        return bool(broadcast_object(Path(path).exists() if self.ctx.is_main else None, self.ctx))

    def read_resume_state(self, path: str | os.PathLike) -> dict[str, Any]:
        """The checkpoint dict at ``path``, read by rank 0 alone and broadcast to every rank
        (collective under DDP; other ranks never open the file, which their node may lack).

        Raises:
            CheckpointError: on every rank when rank 0 cannot read it.
        """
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

    def resume_differences(self, ckpt: dict[str, Any]) -> tuple[list[str], list[str]]:
        """How a checkpoint's run differs from this trainer: (network differences, which no
        resume can bridge; option differences, which ``allow_changes`` accepts), each a list of
        ``"field: checkpoint -> now"``. ``epochs`` and the logging / saving cadence are not
        compared."""
        # A field the checkpoint lacks was added to the config after it was written: the
        # checkpoint's run had its default, so a long run resumes across such additions.
        network = config_differences({**XMFnetConfig().to_dict(), **ckpt["model_config"]},
                                     self.model_config.to_dict())
        options = config_differences(TrainConfig.stored(ckpt["train_config"]), self.config.to_dict(),
                                     skip=_FREE_OPTIONS)
        if ckpt.get("world_size", 1) != self.ctx.world_size:
            options.append(f"world_size: {ckpt.get('world_size', 1)} -> {self.ctx.world_size}")
        return network, options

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
            ResumeMismatch: listing every difference. CheckpointError: an unreadable file.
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
        # Older checkpoints have no progress: their resumed epochs average the steps after the resume.
        progress = ckpt.get("epoch_progress", {"sums": {}, "counts": {}, "seconds": 0.0})
        self.tally = EpochTally.restored(progress, self.ctx.is_main)
        rng = ckpt["rng"]
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"][: torch.cuda.device_count()])
        random.setstate(rng["python"])
        if self.ctx.rank < len(rng["augment"]):
            self.generator.set_state(rng["augment"][self.ctx.rank])
        kept: list[str] = []
        if self.ctx.is_main and self.metrics_path is not None and self.metrics_path.exists():
            lines = self.metrics_path.read_text().splitlines()
            kept = [ln for ln in lines if ln.strip() and json.loads(ln).get("step", 0) <= self.step]
            self.metrics_path.write_text("".join(ln + "\n" for ln in kept))
        override = {"kind": "override", "epoch": self.epoch, "step": self.step, "changes": options}
        # a resume that stopped before its first step saved nothing: the next one finds the same
        # checkpoint and the same changes, recorded once (``log`` writes json.dumps lines)
        if options and json.dumps(override) not in kept:
            self.log(override)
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
        """Start from the weights of a checkpoint, ours or the authors' (detected), keeping this
        trainer's fresh optimizer, schedule and counters (fine-tuning).

        The checkpoint's network must be this trainer's (same config). Returns the checkpoint's
        info (``xmfnet.checkpoints.load_any``).

        Raises:
            CheckpointError: for an unreadable file or one holding another network.
        """
        config, state, info = load_any(path)
        if config != self.model_config:
            diff = config_differences(config.to_dict(), self.model_config.to_dict())
            raise CheckpointError(f"{path}: holds another network than the one being trained "
                                  f"(checkpoint -> now: {'; '.join(diff)})")
        self.model.load_state_dict(state, strict=True)
        return info

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, out_dir: str | os.PathLike | None = None, **kwargs: Any):
        """Rebuild a trainer from the configs stored in a checkpoint and restore its state.

        ``kwargs`` go to the constructor (resample, mixup, device, progress).
        """
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        trainer = cls(XMFnetConfig.from_dict(ckpt["model_config"]), TrainConfig.from_dict(ckpt["train_config"]),
                      out_dir, **kwargs)
        trainer.load_checkpoint(path)
        return trainer
