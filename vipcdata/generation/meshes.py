"""Mesh inputs: find them (ShapeNetCore v1/v2 trees, folders, globs, list files), load, check,
normalise to the unit sphere."""

from __future__ import annotations

import glob
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..layout import SYNSETS, category_id

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
# Largest texture side the renderer gets: views are a few hundred pixels wide.
MAX_TEXTURE = 1024
MAX_EXTENT = 1e6   # bounding-box diagonal limits, in the file's own units
MIN_EXTENT = 1e-9


class MeshError(ValueError):
    """A mesh that cannot be used; the message says why."""


@dataclass(frozen=True)
class MeshSource:
    """One input mesh and where it goes in the output tree."""

    path: Path
    synset: str
    model: str


@dataclass
class Object3D:
    """A normalised object ready for rendering and sampling.

    Attributes:
        vertices: (V, 3) float64, merged geometry of all parts, inside the unit sphere.
        faces: (F, 3) int64 into ``vertices``; zero-area faces removed.
        parts: trimesh parts with their own visuals (colours, textures) in the same frame, for
            the renderer.
        center: (3,) float64 and ``scale``: normalised = (original - center) / scale.
    """

    vertices: np.ndarray
    faces: np.ndarray
    parts: list
    center: np.ndarray
    scale: float

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64 triangle corners."""
        return self.vertices[self.faces]


def category_synset(name: str) -> str:
    """Synset folder for a category name, a synset id, or any other name (lower case):
    :func:`vipcdata.layout.category_id`."""
    try:
        return category_id(name)
    except ValueError as e:
        raise MeshError(str(e)) from None


_SAFE_ID = re.compile(r"[^A-Za-z0-9_.-]+")


def _is_synset(name: str) -> bool:
    return name in SYNSETS.values() or bool(re.fullmatch(r"\d{8}", name))


def _source_for(path: Path, category: str | None) -> MeshSource:
    # ShapeNetCore v1: <syn>/<model>/model.obj; v2: <syn>/<model>/models/model_normalized.obj
    if path.name == "model.obj" and _is_synset(path.parent.parent.name):
        return MeshSource(path, category_synset(category) if category else
                          path.parent.parent.name, path.parent.name)
    # Any mesh format named model_normalized under models/ (the open corpus writes .glb there).
    if path.stem == "model_normalized" and path.parent.name == "models":
        model_dir = path.parent.parent
        return MeshSource(path, category_synset(category) if category else
                          model_dir.parent.name, model_dir.name)
    if category:
        synset = category_synset(category)
    elif _is_synset(path.parent.name) or path.parent.name.lower() in SYNSETS:
        synset = category_synset(path.parent.name)
    else:
        raise MeshError(f"{path}: cannot tell its category (not in a synset folder); "
                        f"pass --category NAME")
    return MeshSource(path, synset, _SAFE_ID.sub("_", path.stem))


def find_meshes(spec: str, category: str | None = None) -> list[MeshSource]:
    """Resolve ``--meshes``: a folder (ShapeNetCore v1/v2 or any tree of mesh files), a glob, or
    a text file with one path per line (relative paths are relative to the list file).

    Model ids that collide (same file stem in two folders) get a short hash of the path.
    """
    p = Path(spec)
    if p.is_file() and p.suffix.lower() not in MESH_SUFFIXES:
        base = p.parent
        paths = []
        for line in p.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                q = Path(line)
                paths.append(q if q.is_absolute() else base / q)
    elif p.is_file():
        paths = [p]
    elif p.is_dir():
        paths = [q for q in p.rglob("*") if q.suffix.lower() in MESH_SUFFIXES and q.is_file()]
    else:
        paths = [Path(q) for q in glob.glob(spec, recursive=True)
                 if Path(q).suffix.lower() in MESH_SUFFIXES]
        if not paths:
            raise FileNotFoundError(f"--meshes {spec}: no such file or folder, and no mesh "
                                    f"files match it as a glob")
    sources = [_source_for(q, category) for q in sorted(set(paths))]
    counts: dict[tuple[str, str], int] = {}
    for s in sources:
        counts[(s.synset, s.model)] = counts.get((s.synset, s.model), 0) + 1
    out = []
    for s in sources:
        if counts[(s.synset, s.model)] > 1:
            digest = hashlib.sha1(str(s.path).encode()).hexdigest()[:8]
            s = MeshSource(s.path, s.synset, f"{s.model}_{digest}")
        out.append(s)
    return out


_FORMAT_NAMES = {".obj": "OBJ", ".ply": "PLY", ".stl": "STL", ".off": "OFF", ".glb": "GLB", ".gltf": "glTF"}
_TEXT_FORMATS = (".obj", ".off", ".gltf")


def _looks_binary(head: bytes) -> bool:
    """NUL bytes, or more than 1% control characters other than whitespace."""
    if b"\x00" in head:
        return True
    control = sum(1 for b in head if b < 32 and b not in b"\t\n\r\f\v")
    return control > 0.01 * max(len(head), 1)


def _magic_format(head: bytes) -> str | None:
    """The format a file's first bytes announce, for formats with a signature."""
    if head.startswith(b"ply"):
        return ".ply"
    if head.startswith(b"glTF"):
        return ".glb"
    return None


def diagnose_mesh_file(path: Path) -> str | None:
    """Why a mesh file cannot be loaded, found from its size and first bytes before any parser
    runs (so the reason is the file's, not a parser's internal error), or None if it looks fine.

    Catches: unreadable (permission denied, ...), empty, another format under this extension,
    binary data in a text format, a PLY header that never ends, a binary STL shorter than the
    triangle count its header announces, a GLB without its signature.
    """
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except PermissionError:
        return "permission denied (the file cannot be read)"
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if size == 0:
        return "empty file (0 bytes)"
    suffix = path.suffix.lower()
    name = _FORMAT_NAMES.get(suffix, suffix)
    actual = _magic_format(head)
    if actual is not None and actual != suffix and not (actual == ".glb" and suffix == ".gltf"):
        return f"a {_FORMAT_NAMES[actual]} file named {suffix}: give it the {actual} extension"
    if suffix in _TEXT_FORMATS and _looks_binary(head):
        return f"not a valid {name} file: binary data where {name} is a text format"
    if suffix == ".ply":
        if not head.startswith(b"ply"):
            return "not a valid PLY file (it does not start with 'ply')"
        if b"end_header" not in head:
            return "truncated or corrupt PLY file: its header never ends (no end_header)"
    if suffix == ".stl" and not head.lstrip().startswith(b"solid"):
        if size < 84:
            return f"truncated STL file: {size} bytes, a binary STL has at least 84"
        triangles = int.from_bytes(head[80:84], "little")
        if size < 84 + 50 * triangles:
            return (f"truncated STL file: {size} bytes, its header announces {triangles} triangles "
                    f"({84 + 50 * triangles} bytes)")
    if suffix == ".glb" and actual != ".glb":
        return "not a valid GLB file (no glTF signature)"
    return None


def load_parts(path: Path) -> list[trimesh.Trimesh]:
    """Load any supported file as a list of triangle meshes in one frame (scene graph
    transforms applied), each keeping its own visual."""
    path = Path(path)
    reason = diagnose_mesh_file(path)
    if reason is not None:
        raise MeshError(f"{path}: {reason}")
    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as e:  # trimesh raises many types for bad files
        name = _FORMAT_NAMES.get(path.suffix.lower(), path.suffix)
        raise MeshError(f"{path}: truncated or corrupt {name} data ({type(e).__name__}: {e})") from None
    geometry = loaded.dump(concatenate=False)
    parts = [_without_unmapped_texture(g) for g in geometry
             if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    _fit_textures(parts)
    if not parts:
        if geometry:
            raise MeshError(f"{path}: no faces (only points or lines)")
        raise MeshError(f"{path}: empty (no geometry)")
    return parts


def _without_unmapped_texture(part: trimesh.Trimesh) -> trimesh.Trimesh:
    """A part whose material has a texture but which has no texture coordinates for it (real
    OBJ files have them) gets one flat colour, the texture's mean: the renderer's shader would
    need the coordinates."""
    visual = part.visual
    if not isinstance(visual, trimesh.visual.TextureVisuals):
        return part
    image = getattr(visual.material, "image", None) or getattr(visual.material, "baseColorTexture", None)
    if image is None or (visual.uv is not None and len(visual.uv) == len(part.vertices)):
        return part
    rgba = np.asarray(image.convert("RGBA"), np.float64).reshape(-1, 4).mean(axis=0)
    part = part.copy()
    part.visual = trimesh.visual.ColorVisuals(
        part, face_colors=np.tile(np.round(rgba).astype(np.uint8), (len(part.faces), 1)))
    return part


def bounded_texture(image, max_side: int = MAX_TEXTURE):
    """A PIL ``image`` itself, or a copy shrunk so that its longer side is ``max_side`` pixels
    (aspect kept)."""
    if max(image.size) <= max_side:
        return image
    f = max_side / max(image.size)
    return image.resize((max(1, round(image.width * f)), max(1, round(image.height * f))))


def _fit_textures(parts: list[trimesh.Trimesh], max_side: int = MAX_TEXTURE) -> None:
    """Bound, in place, every part's texture (:func:`bounded_texture`), one copy per image so
    that parts sharing an image still share it. The renderer uploads a texture per part: dozens
    of parts with one 4096-pixel atlas took gigabytes and minutes per object, for views of a few
    hundred pixels."""
    shrunk = {}  # id(image) -> (image, its bounded copy); holding the image keeps its id its own
    for part in parts:
        material = getattr(part.visual, "material", None)
        for attr in ("image", "baseColorTexture"):
            image = getattr(material, attr, None)
            if image is None:
                continue
            if id(image) not in shrunk:
                shrunk[id(image)] = (image, bounded_texture(image, max_side))
            setattr(material, attr, shrunk[id(image)][1])


def prepare_object(parts: list[trimesh.Trimesh], name: str) -> Object3D:
    """Merge parts, check them, and normalise to the unit sphere.

    Normalisation: centre = the centre of the axis-aligned bounding box of the used vertices,
    scale = the largest distance from that centre to a vertex, so every vertex ends inside the
    unit sphere and at least one lies on it.
    """
    verts, faces, offset = [], [], 0
    for part in parts:
        v = np.asarray(part.vertices, dtype=np.float64)
        f = np.asarray(part.faces, dtype=np.int64).reshape(-1, 3)
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    vertices = np.concatenate(verts) if verts else np.zeros((0, 3))
    faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    if len(vertices) == 0:
        raise MeshError(f"{name}: empty (no vertices)")
    if not np.isfinite(vertices).all():
        raise MeshError(f"{name}: NaN or infinite vertex coordinates")
    if len(faces) == 0:
        raise MeshError(f"{name}: no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{name}: face indices out of range")
    used = vertices[np.unique(faces)]
    lo, hi = used.min(0), used.max(0)
    extent = float(np.linalg.norm(hi - lo))
    if not MIN_EXTENT <= extent <= MAX_EXTENT:
        raise MeshError(f"{name}: absurd size (bounding-box diagonal {extent:.3g}, allowed "
                        f"{MIN_EXTENT:g}..{MAX_EXTENT:g})")
    center = (lo + hi) / 2.0
    scale = float(np.linalg.norm(used - center, axis=1).max())
    vertices = (vertices - center) / scale
    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / 2
    if not area.sum() > 0:
        raise MeshError(f"{name}: zero surface area")
    # Degenerate faces carry no surface; dropping them keeps sampling and ray casting clean.
    faces = faces[area > 1e-14]
    normalised_parts = []
    for part in parts:
        part = part.copy()
        part.vertices = (np.asarray(part.vertices, dtype=np.float64) - center) / scale
        normalised_parts.append(part)
    return Object3D(vertices=vertices, faces=faces, parts=normalised_parts, center=center,
                    scale=scale)


def load_object(path: Path) -> Object3D:
    """Load, check and normalise one mesh file; raises :class:`MeshError` naming the file."""
    return prepare_object(load_parts(path), str(path))
