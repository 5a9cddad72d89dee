"""`vipc generate`: meshes -> a ShapeNet-ViPC-layout tree (renders, partials, complete clouds).

Every object is produced in a private temporary folder and moved into the tree when complete;
its View folder (holding ``cameras.json``) is moved last, so "View folder present" means
"object complete". Each object draws from its own random stream, seeded from the run seed and
its (synset, model) key, so outputs are byte-identical whatever the worker count or order.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import socket
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import layout
from ..cameras import CameraSampling, reference_rotation, sample_views, to_view_frame
from ..executors import Executor, map_objects
from ..geometry import RayCaster, farthest_point_indices, sample_surface, triangle_areas
from ..images import DEPTH_LEVELS, composite, encode_depth
from ..layout import GT_DIR, PARTIAL_DIR, VIEW_DIR, ObjectKey
from ..sensors import SensorModel, rotate_points, sensor_key
from . import procedural
from .meshes import MeshError, MeshSource, Object3D, load_object, prepare_object
from .partial import (
    METHODS,
    partial_from_depth,
    partial_from_samples,
    partial_from_sensor,
)
from .render import Renderer, raycast_depth

SCHEMA_VERSION = 1
CONVENTION = ("world = normalised object frame (+y up, unit sphere); x_cam = R @ x + t, OpenCV "
              "camera axes (x right, y down, z forward); pixel (col i, row j) centre at (u, v) = "
              "(i, j); view frame of view v = reference_rotation(az_v, el_v) @ x")


@dataclass(frozen=True)
class GenerateConfig:
    """Options of a generation run; they are stored in ``generate.json`` at the tree root.

    Attributes:
        views: views per object.
        size: image width = height in pixels.
        points: points per partial and, unless ``complete_points`` is set, per complete cloud.
        complete_points: points in the complete cloud (0: same as ``points``).
        seed: run seed; every object's stream derives from it and the object's key.
        partial_method: ``samples`` (default) or ``depth``, see :mod:`vipcdata.generation.partial`.
        dense_factor: dense surface samples per output point (before FPS / visibility).
        background: ``transparent`` (RGBA PNG) or ``black`` (RGB PNG, composited on black).
        train_fraction: share of objects (per category) in ``train_list.txt``.
        save_meshes: also write the normalised mesh as ``meshes/<synset>/<model>.ply``.
        sampling: camera ranges (3D-R2N2 defaults).
        sensor: a depth-sensor model for the partials (:mod:`vipcdata.sensors`; needs
            ``partial_method`` depth), or None for exact ones.
    """

    views: int = 24
    size: int = 224
    points: int = 2048
    complete_points: int = 0
    seed: int = 0
    partial_method: str = "samples"
    dense_factor: int = 4
    background: str = "transparent"
    train_fraction: float = 0.8
    save_meshes: bool = False
    sampling: CameraSampling = field(default_factory=CameraSampling)
    sensor: SensorModel | None = None

    def __post_init__(self):
        if self.sensor is not None and self.partial_method != "depth":
            raise ValueError("--sensor models a depth camera: use it with --partial-method depth")
        if self.views < 1 or self.views > 100:
            raise ValueError("--views must be in 1..100 (two-digit view names)")
        if self.size < 16:
            raise ValueError("--size must be at least 16")
        if self.points < 1 or self.complete_points < 0:
            raise ValueError("--points must be positive")
        if 0 < self.complete_points < self.points:
            raise ValueError(f"--complete-points {self.complete_points} is below --points "
                             f"{self.points}: give 0 (the same as --points) or at least "
                             f"{self.points}")
        if self.partial_method not in METHODS:
            raise ValueError(f"--partial-method must be one of {METHODS}")
        if self.background not in ("transparent", "black"):
            raise ValueError("--background must be transparent or black")
        if not 0.0 <= self.train_fraction <= 1.0:
            raise ValueError("--train-fraction must be in [0, 1]")
        if self.dense_factor < 1:
            raise ValueError("dense_factor must be >= 1")

    @property
    def n_complete(self) -> int:
        return self.complete_points or self.points

    def to_json(self) -> dict:
        d = asdict(self)
        d["sampling"] = {k: list(v) if isinstance(v, tuple) else v
                         for k, v in asdict(self.sampling).items()}
        if self.sensor is None:  # absent, as in trees made before sensors existed
            del d["sensor"]
        else:
            d["sensor"] = self.sensor.to_json()
        return d

    @classmethod
    def from_json(cls, d: dict) -> "GenerateConfig":
        d = dict(d)
        s = {k: tuple(v) if isinstance(v, list) else v for k, v in d.pop("sampling").items()}
        sensor = d.pop("sensor", None)
        return cls(sampling=CameraSampling(**s),
                   sensor=SensorModel.from_json(sensor) if sensor else None, **d)


@dataclass(frozen=True)
class Task:
    """One object to make: from a mesh file, or procedural (category + index)."""

    key: ObjectKey
    source: MeshSource | None = None
    category: str | None = None
    index: int = 0

    @property
    def label(self) -> str:
        return str(self.source.path) if self.source else f"procedural {self.category} " \
                                                          f"#{self.index}"


def object_rng(seed: int, key: ObjectKey, stream: str = "") -> np.random.Generator:
    """The random stream of one object (and named sub-stream) of a run seeded ``seed``: keyed by
    SHA-256 of the names, so an object's outputs do not depend on the order or the process that
    builds them."""
    digest = hashlib.sha256(f"{seed}/{key.synset}/{key.model}/{stream}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def procedural_tasks(spec: list[tuple[str, int]], seed: int) -> list[Task]:
    """Tasks for ``n`` procedural shapes of each ``(category, n)``, model names
    ``<category>_<seed>_<index>``."""
    return [Task(ObjectKey(layout.SYNSETS[cat], f"{cat}_{seed}_{i:05d}"), category=cat, index=i)
            for cat, n in spec for i in range(n)]


def mesh_tasks(sources: list[MeshSource]) -> list[Task]:
    """One task per mesh source, keyed by its synset and model name."""
    return [Task(ObjectKey(s.synset, s.model), source=s) for s in sources]


def load_task_object(task: Task, seed: int) -> Object3D:
    """The normalised object of a task: its mesh file read, or its procedural shape built."""
    if task.source is not None:
        return load_object(task.source.path)
    parts = procedural.build(task.category, object_rng(seed, task.key, "shape"))
    return prepare_object(parts, task.label)


def _png(image: np.ndarray) -> bytes:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA if image.shape[2] == 4
                             else cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


_RENDERER = None  # one per process, created on first use inside that process


def _renderer(size: int):
    global _RENDERER
    if _RENDERER is not None and _RENDERER.width != size:
        _RENDERER.close()  # one GL context per process
        _RENDERER = None
    if _RENDERER is None:
        _RENDERER = Renderer(size, size)
    return _RENDERER


@dataclass
class ObjectResult:
    """The outcome of one task: ``status`` "done" or "failed", and the one-line reason."""

    key: ObjectKey
    label: str
    status: str  # done | failed
    reason: str = ""


def build_object(task: Task, cfg: GenerateConfig, timings: dict | None = None) -> dict:
    """Compute every output of one object in memory: {relative path: bytes}.

    Relative paths are inside the dataset root. ``timings`` (if given) accumulates seconds per
    stage: load, sampling, render, visibility, encode.
    """
    timings = {} if timings is None else timings

    def tick(stage, t0):
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0
        return time.perf_counter()

    t = time.perf_counter()
    obj = load_task_object(task, cfg.seed)
    t = tick("load", t)
    rng = object_rng(cfg.seed, task.key)
    views = sample_views(rng, cfg.views, cfg.sampling, cfg.size, cfg.size)
    tri = obj.triangles
    areas = triangle_areas(tri)
    dense, _ = sample_surface(tri, cfg.n_complete * cfg.dense_factor, rng, areas)
    complete = dense[farthest_point_indices(dense, cfg.n_complete)]
    partial_dense = None
    if cfg.partial_method == "samples":
        partial_dense, _ = sample_surface(tri, cfg.points * cfg.dense_factor, rng, areas)
    caster = RayCaster(obj.vertices, obj.faces)
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_normals /= np.linalg.norm(face_normals, axis=1, keepdims=True)
    t = tick("sampling", t)
    renderer = _renderer(cfg.size)
    renderer.set_object(obj)
    files: dict[str, bytes] = {}
    key = task.key
    rel = {tree: f"{tree}/{key.synset}/{key.model}" for tree in layout.TREES}
    partials, view_records = [], []
    for v, view in enumerate(views):
        name = layout.view_name(v)
        t = time.perf_counter()
        depth, hit_face = raycast_depth(caster, view, obj.vertices)
        t = tick("visibility", t)
        rgba = renderer.rgba(view, hit_face, face_normals)
        t = tick("render", t)
        near, far = view.distance - 1.0, view.distance + 1.0
        code = encode_depth(depth, near, far)
        if cfg.partial_method == "samples":
            part = partial_from_samples(caster, view, tri, areas, partial_dense, cfg.points, rng)
        elif cfg.sensor is not None:
            # From the depth as stored and its own stream: a loader applying the sensor to the
            # tree's depth maps gets this partial (clean partials stay as they are).
            part = partial_from_sensor(view, code, near, far, cfg.sensor, cfg.points,
                                       sensor_key(cfg.seed, key.synset, key.model, v))
        else:
            part = partial_from_depth(view, depth, cfg.points, rng)
        t = tick("visibility", t)
        partials.append(part.points)
        if cfg.background == "black":
            image = np.moveaxis(composite(np.moveaxis(rgba, -1, 0), "black"), 0, -1)
        else:
            image = rgba
        files[f"{rel[VIEW_DIR]}/rendering/{name}.png"] = _png(image)
        files[f"{rel[VIEW_DIR]}/silhouette/{name}.png"] = _png(
            np.where(depth > 0, 255, 0).astype(np.uint8))
        files[f"{rel[VIEW_DIR]}/depth/{name}.png"] = _png(code)
        if cfg.sensor is None:  # as the reference moves them
            view_part = to_view_frame(part.points, view.azimuth, view.elevation)
        else:  # as the loader's sensor does
            view_part = rotate_points(part.points, reference_rotation(view.azimuth, view.elevation))
        files[f"{rel[PARTIAL_DIR]}/{name}.dat"] = layout.dat_bytes(view_part)
        files[f"{rel[GT_DIR]}/{name}.dat"] = layout.dat_bytes(
            to_view_frame(complete, view.azimuth, view.elevation))
        view_records.append({**view.to_json(), "depth_near": near, "depth_far": far,
                             "distinct_points": part.distinct,
                             "visible_fraction": round(part.visible_fraction, 6)})
        tick("encode", t)
    t = time.perf_counter()
    files[f"{rel[GT_DIR]}/complete.npy"] = _npy(complete.astype(np.float32))
    files[f"{rel[PARTIAL_DIR]}/partials.npy"] = _npy(np.stack(partials).astype(np.float32))
    files[f"{rel[VIEW_DIR]}/rendering/rendering_metadata.txt"] = "".join(
        view.metadata_line() + "\n" for view in views).encode()
    files[f"{rel[VIEW_DIR]}/rendering/renderings.txt"] = "".join(
        f"{layout.view_name(v)}.png\n" for v in range(len(views))).encode()
    cameras = {
        "schema_version": SCHEMA_VERSION, "convention": CONVENTION,
        "synset": key.synset, "model": key.model,
        "category": layout.CATEGORY_NAMES.get(key.synset, key.synset),
        "source": task.label, "width": cfg.size, "height": cfg.size,
        "normalisation": {"center": obj.center.tolist(), "scale": obj.scale},
        "max_distance": cfg.sampling.max_distance(), "partial_method": cfg.partial_method,
        "depth_encoding": "uint16 PNG: 0 = background, else z = depth_near + (code - 1) / "
                          f"{DEPTH_LEVELS} * (depth_far - depth_near)",
        "faces": int(len(obj.faces)), "views": view_records,
    }
    files[f"{rel[VIEW_DIR]}/{layout.EXTRA_FILES['cameras']}"] = (
        json.dumps(cameras, indent=1) + "\n").encode()
    if cfg.save_meshes:
        import trimesh

        merged = trimesh.util.concatenate(obj.parts) if len(obj.parts) > 1 else obj.parts[0]
        files[f"meshes/{key.synset}/{key.model}.ply"] = merged.export(file_type="ply")
    tick("encode", t)
    return files


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def commit_object(out: Path, key: ObjectKey, files: dict[str, bytes]) -> None:
    """Write an object's files into a private temporary folder, then move them into the tree,
    the View folder last."""
    # Host and pid: workers of several nodes may share the tree.
    work = out / ".work" / f"{key.synset}__{key.model}.{socket.gethostname()}.{os.getpid()}"
    if work.exists():
        shutil.rmtree(work)
    for rel, data in files.items():
        p = work / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    moves = [f"{tree}/{key.synset}/{key.model}" for tree in (PARTIAL_DIR, GT_DIR)]
    moves += [rel for rel in files if rel.startswith("meshes/")]
    moves.append(f"{VIEW_DIR}/{key.synset}/{key.model}")
    for rel in moves:
        src, dst = work / rel, out / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if dst.is_dir():
            shutil.rmtree(dst)
        os.replace(src, dst)
    shutil.rmtree(work)


def run_task(args) -> ObjectResult:
    """Build and commit one object from ``(task, cfg, out)``; any failure becomes a failed
    result with one line naming the object, never an exception that stops the run."""
    task, cfg, out = args
    try:
        commit_object(Path(out), task.key, build_object(task, cfg))
    except (MeshError, ValueError) as e:
        msg = str(e)
        if task.label not in msg:
            msg = f"{task.label}: {msg}"
        return ObjectResult(task.key, task.label, "failed", msg)
    except Exception as e:  # a bug or an environment problem: still one line, run goes on
        return ObjectResult(task.key, task.label, "failed",
                            f"{task.label}: {type(e).__name__}: {e}")
    return ObjectResult(task.key, task.label, "done")


def write_lists(out: Path, cfg: GenerateConfig) -> tuple[int, int]:
    """Write the train and test list files over the complete objects of ``out`` (every view of
    each); returns the (train, test) object counts."""
    keys = layout.complete_objects(out)
    train, test = layout.split_objects(keys, cfg.train_fraction, cfg.seed)
    for name, ks in ((layout.TRAIN_LIST, train), (layout.TEST_LIST, test)):
        items = [(k, v) for k in ks for v in range(cfg.views)]
        layout.atomic_write_bytes(out / name, layout.list_text(items).encode())
    return len(train), len(test)


@dataclass
class Summary:
    """Counts and wall time of a ``generate`` run, printed as one line at its end."""

    done: int = 0
    skipped: int = 0
    failed: int = 0
    seconds: float = 0.0
    train_objects: int = 0
    test_objects: int = 0

    def line(self) -> str:
        return (f"done {self.done}, skipped {self.skipped} (already complete), failed "
                f"{self.failed}, {self.seconds:.1f} s; lists: {self.train_objects} train / "
                f"{self.test_objects} test objects")


def check_tree_config(out: Path, cfg: GenerateConfig) -> None:
    """A tree holds one configuration: refuse to mix outputs of different options."""
    path = out / "generate.json"
    record = {"schema_version": SCHEMA_VERSION, "config": cfg.to_json()}
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("config") != record["config"]:
            diff = sorted(k for k in record["config"]
                          if old.get("config", {}).get(k) != record["config"][k])
            raise ValueError(f"{out} was generated with other options ({', '.join(diff)} "
                             f"differ); use another --out or the same options")
    else:
        layout.atomic_write_bytes(path, (json.dumps(record, indent=1) + "\n").encode())


def generate(tasks: list[Task], out: Path, cfg: GenerateConfig, workers: int = 1,
             progress: bool = True, log=None, executor: Executor | None = None) -> Summary:
    """Make every task's object under ``out``; skip those already complete.

    ``executor`` runs the objects (default: ``workers`` local processes); with Ray, ``out``
    must be a path every node sees (a shared filesystem). Failures are printed (one line each,
    naming the input and the reason) and recorded in ``out/failures.jsonl``; the run goes on.
    """
    from tqdm import tqdm

    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_tree_config(out, cfg)
    shutil.rmtree(out / ".work", ignore_errors=True)  # leftovers of an interrupted run
    t0 = time.perf_counter()
    summary = Summary()
    todo = []
    for task in tasks:
        if (task.key.dir(out, VIEW_DIR) / layout.EXTRA_FILES["cameras"]).is_file():
            summary.skipped += 1
        else:
            todo.append(task)
    args = [(task, cfg, str(out)) for task in todo]
    with contextlib.ExitStack() as stack:
        failures = stack.enter_context(open(out / "failures.jsonl", "w"))
        bar = stack.enter_context(tqdm(total=len(todo), unit="obj", disable=not progress,
                                       dynamic_ncols=True, desc="generate"))
        results = map_objects(run_task, args, executor or Executor(workers=workers),
                              ordered=False)
        stack.callback(results.close)  # an interrupted run stops its workers
        for res in results:
            if res.status == "done":
                summary.done += 1
            else:
                summary.failed += 1
                bar.write(f"failed: {res.reason}")
                failures.write(json.dumps({"synset": res.key.synset, "model": res.key.model,
                                           "input": res.label, "reason": res.reason}) + "\n")
                failures.flush()
            bar.set_postfix(failed=summary.failed)
            bar.update()
    summary.train_objects, summary.test_objects = write_lists(out, cfg)
    summary.seconds = time.perf_counter() - t0
    log(summary.line())
    return summary
