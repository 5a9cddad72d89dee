"""Reading any ShapeNet-ViPC-layout tree: ours (``vipc generate``) and the public release.

What differs between the two and how it is handled (docs/FORMAT.md, "Reading trees"):

* Views: ``cameras.json`` when present (ours), else the lines of ``rendering_metadata.txt``.
* Clouds: ``.dat`` pickles through :func:`vipcdata.layout.read_dat` (numpy arrays only, nothing
  executed); partials may have any number of points.
* Images: 8-bit gray, RGB or RGBA PNGs of any square size, resized to ``image_size`` (224) with
  bilinear filtering on premultiplied colour (so transparent pixels do not bleed into edges);
  alpha is kept, background handling is a load-time choice (``PairConfig.background``).
* Silhouettes: ``silhouette/<VV>.png`` when the tree has them (ours); the release has none and
  the loaders derive them from alpha.
* Cameras: ``cameras.json`` (ours) is authoritative; the release only has the metadata lines, and
  :class:`ReleaseCameras` turns them into K, R, t at load time (unverified, overridable).

Bad objects (missing view, unreadable file, refused pickle) raise :class:`TreeError` naming the
file, so a caller can report and skip them. A tree may come from someone else, so every file is
opened only once it is known to be a regular file inside the tree: a symlink that leads out of
it (which would pack a file of this machine into the shards) or a FIFO or device (which could
block the read) is refused with the reason.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import layout
from ..cameras import (
    BLENDER_DEFAULT_FOV_DEG,
    intrinsics,
    scale_intrinsics,
    world_to_camera,
)
from ..images import resize_image
from ..layout import ObjectKey
from .payloads import PNG_SIGNATURE
from .schema import MAX_IMAGE_SIZE


class TreeError(ValueError):
    """One object of a tree cannot be read (the message names the file and the problem)."""


@dataclass(frozen=True)
class ReleaseCameras:
    """K, R, t for trees without ``cameras.json`` (the public release), from the metadata lines.

    UNVERIFIED against the release: we assume 3D-R2N2's renderer (Blender's default lens, not the
    fov written in column 5), a camera at ``distance_ratio * max_distance`` looking at the origin,
    and the view frame convention of :mod:`vipcdata.cameras` (in view v's frame the camera is
    ``R = diag(1, -1, -1)``, ``t = (0, 0, d_v)``). Override the fields if the release disagrees.

    Attributes:
        fov_deg: horizontal field of view used for K, degrees (Blender default, 49.134).
        max_distance: distance for ratio 1, in the units of the ``.dat`` clouds (3D-R2N2: 1.75).
        use_file_fov: take the fov from column 5 instead of ``fov_deg``.
    """

    fov_deg: float = BLENDER_DEFAULT_FOV_DEG
    max_distance: float = 1.75
    use_file_fov: bool = False

    def cameras(self, metadata: np.ndarray, size: int):
        """World->camera K (V, 3, 3), R (V, 3, 3), t (V, 3) float64 for (V, 5) metadata rows."""
        K, R, t = [], [], []
        for az, el, _inplane, ratio, fov in metadata:
            K.append(intrinsics(fov if self.use_file_fov else self.fov_deg, size, size))
            R_v, t_v = world_to_camera(az, el, ratio * self.max_distance)
            R.append(R_v)
            t.append(t_v)
        return np.array(K), np.array(R), np.array(t)


@dataclass
class TreeObject:
    """Everything of one object that goes into a sample.

    Attributes:
        key: (synset, model). category: name (``airplane``) or the synset when unknown.
        listed_views: views the split's list names for this object (all views for by-object).
        partials, gts: per view (N_v, 3) / (P_v, 3) float32 clouds in that view's frame.
        images: per view (S, S, 3|4) uint8 BGR(A), resized to the requested size.
        silhouettes: per view (S, S) uint8 0/255, or None.
        metadata: (V, 5) float64 az, el, inplane, ratio, fov.
        K, R, t: (V, 3, 3), (V, 3, 3), (V, 3) float64 from ``cameras.json`` (K rescaled to S),
            or None.
        source_image_size: side of the images in the tree. camera_source: ``cameras.json`` or
            ``rendering_metadata``.
        depth: per view (D, D) uint16 depth codes at the tree's size D (``depth/<VV>.png``), or
            None (not asked for). depth_range: per view (depth_near, depth_far), or None.
        depth_K: (V, 3, 3) float64 intrinsics at the depth maps' size, or None.
    """

    key: ObjectKey
    category: str
    listed_views: list
    partials: list
    gts: list
    images: list
    silhouettes: list | None
    metadata: np.ndarray
    K: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    source_image_size: int
    camera_source: str
    depth: list | None = None
    depth_range: list | None = None
    depth_K: np.ndarray | None = None


def _in_tree(root: Path, path: Path) -> bool:
    """Whether ``path`` exists; raise TreeError if it leads outside ``root`` (symlinks
    followed) or is not a regular file."""
    real = os.path.realpath(path)
    top = os.path.realpath(root)
    if os.path.commonpath([top, real]) != top:
        raise TreeError(f"{path}: refused, a symlink that leads outside the tree ({real})")
    try:
        mode = os.stat(real).st_mode
    except FileNotFoundError:
        return False
    if not stat.S_ISREG(mode):
        raise TreeError(f"{path}: refused, not a regular file (a folder, FIFO, socket or "
                        f"device)")
    return True


def _check_png_size(path: Path) -> None:
    """Refuse a PNG whose header claims more than ``MAX_IMAGE_SIZE`` px a side before cv2
    decodes it (and allocates for it)."""
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == PNG_SIGNATURE and head[12:16] == b"IHDR":
        w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if max(w, h) > MAX_IMAGE_SIZE:
            raise TreeError(f"{path}: refused, its header says {w} x {h} px (more than "
                            f"{MAX_IMAGE_SIZE} a side)")


def _read_png(root: Path, path: Path, mask: bool = False) -> np.ndarray:
    if not _in_tree(root, path):
        raise TreeError(f"{path}: missing")
    _check_png_size(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise TreeError(f"{path}: unreadable image")
    if img.dtype != np.uint8:
        raise TreeError(f"{path}: expected 8-bit pixels, got {img.dtype}")
    if img.shape[0] != img.shape[1]:
        raise TreeError(f"{path}: expected a square image, got {img.shape[1]}x{img.shape[0]}")
    if mask:
        if img.ndim == 3:
            img = img[..., 0]
        return np.where(img > 127, 255, 0).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] not in (3, 4):
        raise TreeError(f"{path}: expected gray, RGB or RGBA, got {img.shape[2]} channels")
    return img


def _read_cloud(root: Path, path: Path) -> np.ndarray:
    if not _in_tree(root, path):
        raise TreeError(f"{path}: missing")
    try:
        pts = layout.read_dat(path)
    except ValueError as e:  # UnsafePickleError included; the message names the file
        raise TreeError(str(e)) from None
    if len(pts) == 0:
        raise TreeError(f"{path}: empty cloud")
    return pts


def _views_and_cameras(root: Path, key: ObjectKey):
    """(V, 5) metadata and the cameras.json K, R, t (or None) of one object."""
    vdir = key.dir(root, layout.VIEW_DIR)
    if not vdir.is_dir():
        raise TreeError(f"{vdir}: missing (object not in the tree)")
    cam_path = vdir / layout.EXTRA_FILES["cameras"]
    if _in_tree(root, cam_path):
        try:
            views = json.loads(cam_path.read_text())["views"]
            meta = np.array([[v["azimuth"], v["elevation"], v["inplane"], v["distance_ratio"],
                              v["fov"]] for v in views], dtype=np.float64)
            K = np.array([v["K"] for v in views], dtype=np.float64)
            R = np.array([v["R"] for v in views], dtype=np.float64)
            t = np.array([v["t"] for v in views], dtype=np.float64)
            width = int(views[0]["width"])
            ranges = [(v.get("depth_near"), v.get("depth_far")) for v in views]
        except (ValueError, KeyError, TypeError, IndexError) as e:
            raise TreeError(f"{cam_path}: unreadable cameras ({type(e).__name__}: {e})") from None
        return meta, (K, R, t, width, ranges)
    meta_path = layout.rendering_dir(root, key) / "rendering_metadata.txt"
    if not _in_tree(root, meta_path):
        raise TreeError(f"{meta_path}: missing (and no {layout.EXTRA_FILES['cameras']})")
    try:
        rows = layout.read_rendering_metadata(meta_path)
    except ValueError as e:
        raise TreeError(str(e)) from None
    if not rows:
        raise TreeError(f"{meta_path}: no views")
    return np.array(rows, dtype=np.float64), None


def _read_depth(root: Path, path: Path, size: int) -> np.ndarray:
    if not _in_tree(root, path):
        raise TreeError(f"{path}: missing")
    _check_png_size(path)
    code = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if code is None or code.dtype != np.uint16 or code.shape != (size, size):
        raise TreeError(f"{path}: expected a {size}x{size} uint16 depth PNG")
    return code


def read_object(root, key: ObjectKey, listed_views=None, image_size: int = 224,
                depth: bool = False) -> TreeObject:
    """Read every view of one object.

    Args:
        root: dataset root. listed_views: the views a list names (None: all).
        image_size: side of the stored images (0: keep the tree's size).
        depth: also read the depth maps (at the tree's size) and their ranges (ours only).
    Raises:
        TreeError: a view's file is missing or unreadable, a pickle is refused, sizes disagree.
    """
    root = Path(root)
    metadata, cams = _views_and_cameras(root, key)
    views = len(metadata)
    listed = list(range(views)) if listed_views is None else sorted(set(listed_views))
    if listed and listed[-1] >= views:
        raise TreeError(f"{key.dir(root, layout.VIEW_DIR)}: list names view {listed[-1]:02d} "
                        f"but the object has {views} views")
    partials = [_read_cloud(root, layout.partial_path(root, key, v)) for v in range(views)]
    gts = [_read_cloud(root, layout.gt_path(root, key, v)) for v in range(views)]
    raw = [_read_png(root, layout.image_path(root, key, v)) for v in range(views)]
    src_size = raw[0].shape[0]
    for v, img in enumerate(raw):
        if img.shape[:2] != raw[0].shape[:2] or img.shape[2] != raw[0].shape[2]:
            raise TreeError(f"{layout.image_path(root, key, v)}: {img.shape} differs from view "
                            f"00's {raw[0].shape}")
    size = image_size or src_size
    images = [resize_image(img, size) for img in raw]
    sil_dir = key.dir(root, layout.VIEW_DIR) / "silhouette"
    silhouettes = None
    if sil_dir.is_dir():
        silhouettes = []
        for v in range(views):
            path = sil_dir / f"{layout.view_name(v)}.png"
            sil = _read_png(root, path, mask=True)
            if sil.shape[0] != src_size:
                raise TreeError(f"{path}: size {sil.shape[0]} differs from the image's {src_size}")
            if size != src_size:
                sil = np.where(resize_image(sil, size) > 127, 255, 0).astype(np.uint8)
            silhouettes.append(sil)
    K = R = t = None
    source = "rendering_metadata"
    codes = ranges = depth_K = None
    vdir = key.dir(root, layout.VIEW_DIR)
    if depth and cams is None:
        raise TreeError(f"{vdir}: no {layout.EXTRA_FILES['cameras']}, so no depth maps")
    if cams is not None:
        K, R, t, width, ranges = cams
        if width != src_size:
            raise TreeError(f"{vdir}: cameras.json width {width} differs from the images' "
                            f"{src_size}")
        depth_K = K
        K = scale_intrinsics(K, size / src_size) if size != src_size else K
        source = "cameras.json"
    if depth:
        if any(near is None or far is None for near, far in ranges):
            raise TreeError(f"{vdir / layout.EXTRA_FILES['cameras']}: views lack depth_near / "
                            f"depth_far")
        codes = [_read_depth(root, vdir / "depth" / f"{layout.view_name(v)}.png", src_size)
                 for v in range(views)]
    else:
        ranges = depth_K = None
    return TreeObject(key=key, category=layout.CATEGORY_NAMES.get(key.synset, key.synset),
                      listed_views=listed, partials=partials, gts=gts, images=images,
                      silhouettes=silhouettes, metadata=metadata, K=K, R=R, t=t,
                      source_image_size=src_size, camera_source=source, depth=codes,
                      depth_range=ranges, depth_K=depth_K)


def tree_objects(root) -> list[ObjectKey]:
    """Every object with a View folder (ours and the release alike), sorted."""
    view_root = Path(root) / layout.VIEW_DIR
    if not view_root.is_dir():
        raise FileNotFoundError(f"{root}: no {layout.VIEW_DIR} folder; not a ShapeNet-ViPC tree")
    return sorted(ObjectKey(s.name, m.name) for s in view_root.iterdir() if s.is_dir()
                  for m in s.iterdir() if m.is_dir())


def resolve_categories(names) -> set[str]:
    """Category names, aliases, synset ids or custom names -> their folder ids
    (:func:`vipcdata.layout.category_id`; blank entries are skipped)."""
    return {layout.category_id(name) for name in names if name.strip()}


def split_name(list_path: str) -> str:
    """``train_list2.txt`` -> ``train``; ``val.txt`` -> ``val``."""
    stem = Path(list_path).name.split(".")[0]
    return stem.split("_list")[0] or stem


@dataclass(frozen=True)
class SplitSpec:
    """Which objects (and listed views) go into which split.

    Attributes:
        lists: ((split name, list file), ...); list paths are tried as given, then under the root.
        by_object: fraction of objects per synset in ``train`` (the rest in ``test``), used when
            ``lists`` is empty; seeded by ``seed`` (the same split ``vipc generate`` makes).
        categories: synset ids to keep (empty: all).
        seed: seed of the by-object split.
    """

    lists: tuple = ()
    by_object: float | None = None
    categories: tuple = ()
    seed: int = 0

    def to_json(self) -> dict:
        return {"lists": [list(x) for x in self.lists], "by_object": self.by_object,
                "categories": list(self.categories), "seed": self.seed}


def default_split(root) -> SplitSpec:
    """The tree's own lists when present: ours (``train_list.txt``/``test_list.txt``, by object),
    else the public release's (``train_list2.txt``/``test_list2.txt``, the benchmarks' split);
    else by object, 0.8 of each category in train."""
    root = Path(root)
    for train, test in ((layout.TRAIN_LIST, layout.TEST_LIST),
                        (layout.RELEASE_TRAIN_LIST, layout.RELEASE_TEST_LIST)):
        if (root / train).is_file() and (root / test).is_file():
            return SplitSpec(lists=(("train", train), ("test", test)))
    return SplitSpec(by_object=0.8)


def split_items(root, spec: SplitSpec, log=None) -> dict[str, list[tuple[ObjectKey, list | None]]]:
    """{split: [(object, listed views or None for all)]}, objects sorted within a split.

    With lists, ``log`` (if given) gets one line per split: the list used and its objects and
    pairs, and how many listed objects (and pairs) the tree lacks; those are left out.

    Raises:
        FileNotFoundError / ValueError: a list file is missing or malformed (names it).
    """

    root = Path(root)
    keep = set(spec.categories)
    out: dict[str, list] = {}
    if spec.lists:
        for name, path in spec.lists:
            p = Path(path)
            if not p.is_file() and (root / p).is_file():
                p = root / p
            if not p.is_file():
                raise FileNotFoundError(f"{path}: list file not found (also tried under {root})")
            views: dict[ObjectKey, set] = {}
            for key, v in layout.read_list(p):
                if not keep or key.synset in keep:
                    views.setdefault(key, set()).add(v)
            present = {k for k in views if k.dir(root, layout.PARTIAL_DIR).is_dir()}
            out[name] = [(k, sorted(views[k])) for k in sorted(present)]
            if log is not None:
                pairs = sum(len(views[k]) for k in present)
                line = f"{name}: {p.name}, {len(present)} objects, {pairs} pairs"
                if len(present) < len(views):
                    gone = len(views) - len(present)
                    line += (f"; WARNING: {gone} listed objects ({sum(len(views[k]) for k in views) - pairs} "
                             f"pairs) are not in the tree, left out")
                log(line)
        if keep:
            layout.missing_categories(keep, {k.synset for items in out.values() for k, _ in items},
                                      f"{root} (its lists)")
        return out
    everything = tree_objects(root)
    if keep:
        layout.missing_categories(keep, {k.synset for k in everything}, str(root))
    keys = [k for k in everything if not keep or k.synset in keep]
    train, test = layout.split_objects(keys, 0.8 if spec.by_object is None else spec.by_object,
                                spec.seed)
    return {"train": [(k, None) for k in train], "test": [(k, None) for k in test]}

