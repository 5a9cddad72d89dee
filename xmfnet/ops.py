"""Point cloud operations on batched tensors: nearest neighbours, Chamfer distance,
farthest point sampling and gather helpers. PyTorch throughout, except two CPU float32 loops
that are compiled (numba): FPS through :func:`vipcdata.geometry.farthest_point_indices` and
kNN's K-smallest selection (:mod:`xmfnet.knn_kernel`).

Conventions (as in PyTorch3D): clouds are batch-first, channels-last tensors,
``(B, N, D)`` with ``D = 3`` for coordinates or ``D = C`` for features. Every
distance returned here is a *squared* Euclidean distance unless stated otherwise.

Nearest-neighbour searches never keep a full ``(B, N, M)`` distance matrix alive:
indices are found block by block without autograd, and the distances that are
returned are recomputed from the gathered neighbours, so gradients flow through
``(B, N, K, D)`` differences only.
"""

from __future__ import annotations

import collections
import warnings
from typing import NamedTuple

import torch

from vipcdata.geometry import farthest_point_indices

# Upper bound on the entries of one distance block. On CPU small blocks stay in cache and are
# fastest (2**20 floats = 4 MB: 32 query rows at B=16, M=2048; docs/BENCHMARKS.md, "xmfnet
# training"); on GPU larger blocks (256 MB) mean fewer kernel launches.
DEFAULT_CHUNK_ELEMENTS = {"cpu": 1 << 20, "cuda": 1 << 26}


def _as_float(x: torch.Tensor) -> torch.Tensor:
    """Half-precision inputs are promoted: nearest-neighbour ranking in fp16/bf16 is too coarse."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _rows_per_block(batch: int, cols: int, chunk_elements: int | None, device: torch.device) -> int:
    if chunk_elements is None:
        chunk_elements = DEFAULT_CHUNK_ELEMENTS.get(device.type, DEFAULT_CHUNK_ELEMENTS["cpu"])
    budget = int(chunk_elements)
    return max(1, budget // max(1, batch * cols))


def _check_clouds(x: torch.Tensor, y: torch.Tensor) -> None:
    if x.dim() != 3 or y.dim() != 3:
        raise ValueError(f"expected (B, N, D) and (B, M, D) tensors, got {tuple(x.shape)} and {tuple(y.shape)}")
    if x.shape[0] != y.shape[0] or x.shape[2] != y.shape[2]:
        raise ValueError(f"batch size or dimension mismatch: {tuple(x.shape)} vs {tuple(y.shape)}")


def _augment(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lift clouds so that one batched matmul yields squared distances.

    ``[x, 1, |x|^2] . [-2 y, |y|^2, 1] = |x - y|^2``: a single GEMM per block, with no
    extra elementwise passes over the (B, c, M) block.

    Args:
        x: (B, N, D) float, y: (B, M, D) float.
    Returns:
        (B, N, D + 2) and (B, D + 2, M) float.
    """
    x_aug = torch.cat([x, torch.ones_like(x[..., :1]), (x * x).sum(-1, keepdim=True)], dim=-1)
    y_aug = torch.cat([-2.0 * y, (y * y).sum(-1, keepdim=True), torch.ones_like(y[..., :1])], dim=-1)
    return x_aug, y_aug.transpose(1, 2).contiguous()


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather rows of a batched cloud.

    Args:
        points: (B, N, C) float.
        idx: (B, *S) int64 indices into N (any trailing shape S, e.g. (B, K) or (B, N, K)).

    Returns:
        (B, *S, C) with ``out[b, s] = points[b, idx[b, s]]``; differentiable w.r.t. ``points``.
    """
    B, _, C = points.shape
    flat = idx.reshape(B, -1)
    out = points.gather(1, flat.unsqueeze(-1).expand(-1, -1, C))
    return out.view(*idx.shape, C)


def knn_indices(
    x: torch.Tensor, y: torch.Tensor, K: int, chunk_elements: int | None = None
) -> torch.Tensor:
    """Indices of the K nearest references of every query (no autograd).

    Args:
        x: (B, N, D) float queries.
        y: (B, M, D) float references, M >= K.
        K: number of neighbours.
        chunk_elements: max entries of one distance block (default per device type:
            ``DEFAULT_CHUNK_ELEMENTS``).

    Returns:
        (B, N, K) int64, sorted by increasing distance. When x is y every point is its
        own first neighbour.
    """
    _check_clouds(x, y)
    B, N, _ = x.shape
    M = y.shape[1]
    if not 1 <= K <= M:
        raise ValueError(f"K={K} must be in [1, M={M}]")
    with torch.no_grad(), torch.autocast(x.device.type, enabled=False):
        x, y = _as_float(x.detach()), _as_float(y.detach())
        x_aug, y_aug = _augment(x, y)
        rows = _rows_per_block(B, M, chunk_elements, x.device)
        out = torch.empty((B, N, K), dtype=torch.long, device=x.device)
        compiled = x.device.type == "cpu" and x.dtype == torch.float32 and K > 1
        if compiled:
            from .knn_kernel import smallest_k_indices
        for s in range(0, N, rows):
            d = torch.bmm(x_aug[:, s : s + rows], y_aug)  # (B, c, M) squared distances
            if K == 1:  # min() gives argmin's first index of the minimum, and is cheaper than topk
                out[:, s : s + rows, 0] = d.min(2).indices
            elif compiled:  # faster than torch.topk on CPU, and ties by index
                block = torch.empty(d.shape[:2] + (K,), dtype=torch.long)
                smallest_k_indices(d.view(-1, M).numpy(), K, block.view(-1, K).numpy())
                out[:, s : s + rows] = block
            else:
                out[:, s : s + rows] = d.topk(K, dim=2, largest=False, sorted=True).indices
    return out


def knn_points(
    x: torch.Tensor, y: torch.Tensor, K: int, chunk_elements: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """K nearest neighbours with differentiable squared distances.

    Args:
        x: (B, N, D) float queries.
        y: (B, M, D) float references.
        K: number of neighbours.
        chunk_elements: see :func:`knn_indices`.

    Returns:
        dists: (B, N, K) float squared distances, differentiable w.r.t. x and y.
        idx: (B, N, K) int64 indices into y, nearest first.
    """
    idx = knn_indices(x, y, K, chunk_elements)
    with torch.autocast(x.device.type, enabled=False):
        x, y = _as_float(x), _as_float(y)
        diff = x.unsqueeze(2) - gather_points(y, idx)
        return (diff * diff).sum(-1), idx


class NearestNeighbours(NamedTuple):
    """Nearest neighbours in both directions between clouds x (B, N, D) and y (B, M, D).

    dist_xy: (B, N) float squared distance from each x to its nearest y.
    idx_xy: (B, N) int64 index of that y.
    dist_yx: (B, M) float squared distance from each y to its nearest x.
    idx_yx: (B, M) int64 index of that x.
    """

    dist_xy: torch.Tensor
    idx_xy: torch.Tensor
    dist_yx: torch.Tensor
    idx_yx: torch.Tensor


def nearest_neighbours(
    x: torch.Tensor, y: torch.Tensor, chunk_elements: int | None = None
) -> NearestNeighbours:
    """Nearest neighbours x -> y and y -> x, each from a blocked sweep of row minima.

    Memory stays at one block. Ties resolve to the lowest index, like ``argmin`` on the full
    matrix. Distances are recomputed from gathered points and are differentiable. (One sweep
    with running column minima would read the matrix once, but on CPU a min over the strided
    dimension costs more than two row sweeps; docs/BENCHMARKS.md, "xmfnet training".)

    Args:
        x: (B, N, D) float.
        y: (B, M, D) float.
        chunk_elements: see :func:`knn_indices`.

    Returns:
        :class:`NearestNeighbours` with (B, N) and (B, M) fields.
    """
    idx_xy = knn_indices(x, y, 1, chunk_elements)[..., 0]
    idx_yx = knn_indices(y, x, 1, chunk_elements)[..., 0]
    with torch.autocast(x.device.type, enabled=False):
        x, y = _as_float(x), _as_float(y)
        dxy = x - gather_points(y, idx_xy)
        dyx = y - gather_points(x, idx_yx)
        return NearestNeighbours((dxy * dxy).sum(-1), idx_xy, (dyx * dyx).sum(-1), idx_yx)


def safe_sqrt(d: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """sqrt with finite gradients: exact above ``eps``, the linear ramp d / sqrt(eps) below
    (continuous at eps, 0 at 0), instead of sqrt's infinite slope at 0.

    Args:
        d: any shape, non-negative float (squared distances).
    """
    root = torch.sqrt(d.clamp_min(eps))
    return torch.where(d > eps, root, d / eps**0.5)


def chamfer_distance(
    x: torch.Tensor,
    y: torch.Tensor,
    norm: int = 1,
    reduction: str = "mean",
    chunk_elements: int | None = None,
) -> torch.Tensor:
    """Chamfer distance between two batched clouds.

    ``norm=1`` (paper eq. 5, the training loss):
        CD = ( mean_i ||x_i - NN_y(x_i)|| + mean_j ||y_j - NN_x(y_j)|| ) / 2
    ``norm=2`` (squared, the field's evaluation convention, *not* halved):
        CD = mean_i ||x_i - NN_y(x_i)||^2 + mean_j ||y_j - NN_x(y_j)||^2

    Args:
        x: (B, N, D) float.
        y: (B, M, D) float.
        norm: 1 (Euclidean) or 2 (squared).
        reduction: "mean" over the batch (scalar) or "none" ((B,) per cloud).
        chunk_elements: see :func:`knn_indices`.

    Returns:
        () or (B,) float, differentiable w.r.t. both clouds.
    """
    nn = nearest_neighbours(x, y, chunk_elements)
    if norm == 1:
        per_cloud = 0.5 * (safe_sqrt(nn.dist_xy).mean(1) + safe_sqrt(nn.dist_yx).mean(1))
    elif norm == 2:
        per_cloud = nn.dist_xy.mean(1) + nn.dist_yx.mean(1)
    else:
        raise ValueError(f"norm must be 1 or 2, got {norm}")
    if reduction == "mean":
        return per_cloud.mean()
    if reduction == "none":
        return per_cloud
    raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")


def sample_farthest_points(
    points: torch.Tensor,
    K: int,
    random_start: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched farthest point sampling (no autograd through the selection).

    The greedy choice is sequential by nature, so the loop runs over the K selected
    samples; each iteration is vectorised over the batch and all N points. CPU float32 points
    go to the compiled loop of :func:`vipcdata.geometry.farthest_point_indices` (one call); on
    CUDA a captured CUDA graph of the tensor loop is replayed (no Python iteration per point);
    elsewhere (e.g. CPU float64) the tensor loop runs. The compiled loop picks what the tensor
    loop picks (ties to the lowest index; tested), the graph replays the loop's own kernels.
    The result is a prefix-stable ordering: the first k indices of a K-sample run equal a
    k-sample run with the same start.

    Args:
        points: (B, N, D) float.
        K: number of samples, 1 <= K <= N.
        random_start: start at a uniformly random index per cloud (drawn from
            ``generator``) instead of index 0.
        generator: torch.Generator used when ``random_start``; its device decides where
            the start indices are drawn.

    Returns:
        sampled: (B, K, D) float, ``gather_points(points, idx)`` (differentiable gather).
        idx: (B, K) int64 indices into N, in selection order.
    """
    if points.dim() != 3:
        raise ValueError(f"expected (B, N, D) points, got {tuple(points.shape)}")
    B, N, _ = points.shape
    if not 1 <= K <= N:
        raise ValueError(f"K={K} must be in [1, N={N}]")
    device = points.device
    with torch.no_grad(), torch.autocast(device.type, enabled=False):
        p = _as_float(points.detach())
        if random_start:
            gen_device = generator.device if generator is not None else device
            cur = torch.randint(N, (B,), generator=generator, device=gen_device).to(device)
        else:
            cur = torch.zeros(B, dtype=torch.long, device=device)
        if device.type == "cpu" and p.dtype == torch.float32:  # one call, not K kernel steps
            idx = torch.from_numpy(farthest_point_indices(p.numpy(), K, cur.numpy()))
        else:
            idx = torch.empty((B, K), dtype=torch.long, device=device)
            if device.type == "cuda":
                _farthest_point_cuda(p, cur, idx)
            else:
                _farthest_point_loop(p, cur, idx)
    return gather_points(points, idx), idx


# CUDA graphs of _farthest_point_loop, one per (shape, K, dtype, device): a replay launches the K
# steps' kernels at once instead of K Python iterations of a few kernels each, every forward.
_FPS_GRAPHS: collections.OrderedDict = collections.OrderedDict()
_FPS_GRAPHS_MAX = 8
_FPS_GRAPH_FAILED: set = set()


def _farthest_point_cuda(p: torch.Tensor, cur: torch.Tensor, idx: torch.Tensor) -> None:
    """:func:`_farthest_point_loop` on CUDA as a replay of a captured graph (the same kernels in
    the same order, so the same indices), captured on the first call for each shape; where
    capture fails (e.g. inside another capture) the loop runs as is."""
    key = (tuple(p.shape), idx.shape[1], p.dtype, p.device)
    if key in _FPS_GRAPH_FAILED or torch.cuda.is_current_stream_capturing():
        _farthest_point_loop(p, cur, idx)
        return
    entry = _FPS_GRAPHS.get(key)
    if entry is None:
        try:
            static_p, static_cur, static_idx = p.clone(), cur.clone(), torch.empty_like(idx)
            side = torch.cuda.Stream(p.device)
            side.wait_stream(torch.cuda.current_stream(p.device))
            with torch.cuda.stream(side):  # warm-up outside the capture, as CUDA graphs ask
                _farthest_point_loop(static_p, static_cur.clone(), static_idx)
            torch.cuda.current_stream(p.device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                _farthest_point_loop(static_p, static_cur, static_idx)
        except RuntimeError as e:
            _FPS_GRAPH_FAILED.add(key)
            warnings.warn(f"farthest point sampling: CUDA graph capture failed ({e}); using the loop",
                          stacklevel=3)
            _farthest_point_loop(p, cur, idx)
            return
        entry = (graph, static_p, static_cur, static_idx)
        _FPS_GRAPHS[key] = entry
        if len(_FPS_GRAPHS) > _FPS_GRAPHS_MAX:
            _FPS_GRAPHS.popitem(last=False)
    _FPS_GRAPHS.move_to_end(key)
    graph, static_p, static_cur, static_idx = entry
    static_p.copy_(p)
    static_cur.copy_(cur)
    graph.replay()
    idx.copy_(static_idx)


def _farthest_point_loop(p: torch.Tensor, cur: torch.Tensor, idx: torch.Tensor) -> None:
    """FPS as K steps of batched tensor ops (any device): ``idx`` (B, K) filled from the start
    indices ``cur`` (B,) over points ``p`` (B, N, D)."""
    min_d = torch.full(p.shape[:2], float("inf"), dtype=p.dtype, device=p.device)
    rows = torch.arange(p.shape[0], device=p.device)
    for i in range(idx.shape[1]):
        idx[:, i] = cur
        diff = p - p[rows, cur].unsqueeze(1)
        min_d = torch.minimum(min_d, (diff * diff).sum(-1))
        cur = min_d.argmax(1)
