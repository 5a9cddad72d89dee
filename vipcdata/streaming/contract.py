"""The consumer's end of a batch: its transport form (uint8 images, packed silhouettes, small
entries by value, or a shared memory slot) -> THE CONTRACT (float32, see
:mod:`vipcdata.streaming.collate`), optionally on a device.
"""

from __future__ import annotations

import numpy as np
import torch


def to_float(batch: dict, device=None, non_blocking: bool = False, arena=None) -> dict:
    """A batch with uint8 ``image`` and ``silhouette`` or ``silhouette_bits`` -> the contract
    (float32, image / 255, silhouette in {0, 1}), optionally moving every tensor to ``device``
    first (convert on the GPU: 4x less to copy). A batch left in a slot of ``arena``
    (``_slot``, see :func:`vipcdata.streaming.collate.collate_pairs`) is read out into new
    tensors and its slot freed."""
    batch = dict(batch)
    ref, small = batch.pop("_slot", None), batch.pop("_small", None)
    if ref is not None and arena is None:
        raise ValueError("this batch is in a SlotArena slot: pass the arena to to_float")
    cuda = device is not None and torch.device(device).type == "cuda"
    pinned = True
    try:
        if ref is not None:
            for k, a in arena.arrays(ref).items():
                # uint8 fields become new tensors below; the rest is copied out (by numpy:
                # torch's threaded copy spins against the busy workers), for a GPU into pinned
                # memory, whence the copy to the device is asynchronous.
                keep = a.dtype == np.uint8 and device is None
                if cuda:
                    batch[k] = _pinned_copy(a)
                    pinned = pinned and batch[k].is_pinned()
                else:
                    batch[k] = torch.from_numpy(a if keep else a.copy())
        if small is not None:  # the transport form of a DataLoader worker (collate_pairs)
            batch.update({k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
                          for k, v in small.arrays.items()})
        # A slot is reused once freed: no asynchronous copies out of it (only out of the
        # pinned copies, which the caching host allocator keeps until their copies are done).
        return _to_contract(batch, device, non_blocking and (ref is None or (cuda and pinned)))
    finally:
        if ref is not None:
            arena.release(ref)


def _pinned_copy(a: np.ndarray) -> torch.Tensor:
    """A copy of ``a`` in page-locked host memory (a plain copy where none can be had)."""
    try:
        t = torch.empty(a.shape, dtype=torch.from_numpy(np.empty(0, a.dtype)).dtype, pin_memory=True)
    except RuntimeError:
        return torch.from_numpy(a.copy())
    t.numpy()[...] = a
    return t


def _to_contract(batch: dict, device, non_blocking: bool) -> dict:
    out = {}
    for k, v in batch.items():
        if k == "silhouette_bits":
            width = batch["image"].shape[-1]
            v = torch.from_numpy(np.unpackbits(v.numpy(), axis=-1, count=width))
            k = "silhouette"
        if isinstance(v, torch.Tensor) and device is not None:
            v = v.to(device, non_blocking=non_blocking)
        if k in ("image", "silhouette") and v.dtype == torch.uint8:
            v = uint8_to_float(v, k == "image")
        out[k] = v
    return out


def uint8_to_float(a: torch.Tensor, scale: bool = True, block: int = 1 << 17) -> torch.Tensor:
    """(...) uint8 -> new (...) float32, ``a / 255`` (``scale``; bit-identical to ToTensor's)
    or ``a``. On CPU: cast, then divide in place, ``block`` elements at a time so each block is
    still in cache for the division (faster than numpy's one-pass cast-and-divide), in numpy, not
    torch (its intra-op threads spin against the loader's workers) nor cv2.LUT (its thread
    pool makes every later fork of the process hang)."""
    if a.device.type != "cpu":
        out = a.float()
        return out.div_(255.0) if scale else out
    out = np.empty(a.shape, np.float32)
    src, dst = a.numpy().reshape(-1), out.reshape(-1)
    for start in range(0, src.size, block):
        d = dst[start:start + block]
        np.copyto(d, src[start:start + block])
        if scale:
            np.divide(d, np.float32(255.0), out=d)
    return torch.from_numpy(out)
