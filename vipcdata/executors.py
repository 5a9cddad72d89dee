"""Where per-object work runs: this process, a local process pool, or a Ray cluster.

`vipc generate` and `vipc shard` hand :func:`map_objects` a module-level function and one
argument tuple per object; results come back to the driver, which alone writes lists,
manifests, progress bars and failure records. A task's outputs depend only on its arguments,
so the tree or shards are byte-identical whatever runs them.

Ray (``pip install vipc-toolkit[ray]``): tasks go to Ray's long-lived worker processes, which
are started by Ray, never forked from the driver, so each builds its own GL context and Embree
scene on first use and keeps them for the tasks that follow; the driver never makes one. A task
whose worker or node dies is retried (``max_retries``); an object is committed by renames, so a
lost task leaves nothing half-written. At most ``window`` tasks are in flight at once: the
driver's memory stays bounded and results stream back as they finish.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

EXECUTORS = ("local", "ray")


@dataclass
class Executor:
    """How to run per-object tasks.

    Attributes:
        kind: ``local`` (this process, or a spawn pool of ``workers`` processes) or ``ray``.
        workers: local processes (``local``); ignored by Ray, which uses the cluster's CPUs.
        ray_address: ``ray.init`` address: ``auto`` (a running cluster, e.g. under ``ray
            job submit``), ``HOST:PORT``, ``ray://HOST:PORT``, or None for a local Ray on this
            machine. Ray already initialised in this process is used as it is.
        ray_cpus_per_task: CPUs Ray reserves for each task (rendering and ray casting use one).
        max_retries: times Ray reruns a task whose worker or node died.
    """

    kind: str = "local"
    workers: int = 1
    ray_address: str | None = None
    ray_cpus_per_task: float = 1.0
    max_retries: int = 3

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}, got {self.kind!r}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if not self.ray_cpus_per_task > 0:
            raise ValueError(f"--ray-cpus-per-task must be > 0, got {self.ray_cpus_per_task}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")

    def describe(self) -> str:
        if self.kind == "local":
            return f"local, {self.workers} process{'es' if self.workers > 1 else ''}"
        import ray

        cpus = int(ray.cluster_resources().get("CPU", 0))
        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        return f"ray, {nodes} node{'s' if nodes != 1 else ''}, {cpus} CPUs"


def _ray():
    try:
        import ray
    except ImportError:
        raise ValueError("the ray executor needs Ray: pip install 'vipc-toolkit[ray]'") from None
    return ray


def start(executor: Executor) -> None:
    """Connect to (or start) Ray for a ``ray`` executor; nothing for ``local``."""
    if executor.kind != "ray":
        return
    ray = _ray()
    if not ray.is_initialized():
        ray.init(address=executor.ray_address, log_to_driver=False,
                 include_dashboard=False)


def map_objects(fn: Callable, args: Iterable[tuple], executor: Executor,
                ordered: bool) -> Iterator:
    """``fn(a)`` for each ``a`` of ``args``, in order when ``ordered``, else as they finish.

    ``fn`` must be importable by workers (a module-level function); ``fn`` should catch the
    errors of bad inputs and return them, since an exception raised here ends the run.
    """
    args = list(args)
    if executor.kind == "ray":
        yield from _ray_map(fn, args, executor, ordered)
    elif executor.workers > 1 and len(args) > 1:
        # spawn: a GL context must never be inherited through fork.
        with mp.get_context("spawn").Pool(min(executor.workers, len(args))) as pool:
            yield from (pool.imap if ordered else pool.imap_unordered)(fn, args, chunksize=1)
    else:
        yield from map(fn, args)


def _ray_map(fn: Callable, args: list, executor: Executor, ordered: bool) -> Iterator:
    ray = _ray()
    start(executor)
    remote = ray.remote(num_cpus=executor.ray_cpus_per_task,
                        max_retries=executor.max_retries)(fn)
    slots = max(1, int(ray.cluster_resources().get("CPU", 1) / executor.ray_cpus_per_task))
    window = 2 * slots  # every worker busy, one task queued behind each
    pending, todo = deque(), iter(args)

    def submit(n: int) -> None:
        for a in todo:
            pending.append(remote.remote(a))
            n -= 1
            if n == 0:
                return

    submit(window)
    try:
        while pending:
            if ordered:
                ref = pending.popleft()
            else:
                done, _ = ray.wait(list(pending), num_returns=1)
                ref = done[0]
                pending.remove(ref)
            result = ray.get(ref)
            submit(1)
            yield result
    finally:
        for ref in pending:  # an interrupted driver leaves no work running for it
            ray.cancel(ref, force=True)
