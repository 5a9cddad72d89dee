"""Models out of the corpus's packages into mesh files ``vipc generate`` reads: Sweet Home 3D's
OBJ folders copied (turned upright), AC3D models converted to GLB with Assimp."""

from __future__ import annotations

import re
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np

from .corpus_sources import Candidate, CorpusError
from .meshes import MAX_TEXTURE, MESH_SUFFIXES, bounded_texture


def _rotate_obj(text: str, rotation: tuple) -> str:
    """OBJ text with its vertex positions and normals turned by the row-major 3x3 ``rotation``
    (how Sweet Home 3D stands a model upright)."""
    R = np.asarray(rotation, np.float64).reshape(3, 3)

    def turn(m):
        v = R @ np.array([float(m.group(2)), float(m.group(3)), float(m.group(4))])
        return f"{m.group(1)} {v[0]:.6g} {v[1]:.6g} {v[2]:.6g}{m.group(5)}"
    number = r"(-?[\d.]+(?:[eE][-+]?\d+)?)"
    return re.sub(rf"^(vn?)\s+{number}\s+{number}\s+{number}(.*)$", turn, text, flags=re.M)


def source_bytes(c: Candidate, root: Path) -> bytes:
    """The model's source mesh file: its OBJ inside the library, or its AC3D file."""
    if c.member:
        with zipfile.ZipFile(root / c.file) as z:
            return z.read(c.member)
    return (root / c.file).read_bytes()


def write_sh3f_model(c: Candidate, root: Path, dest: Path) -> None:
    """Copy the model's folder out of its library into ``dest``, its OBJ renamed
    ``model_normalized.obj`` (turned upright where the catalog says so)."""
    member = PurePosixPath(c.member)
    with zipfile.ZipFile(root / c.file) as z:
        source = z.read(str(member))
        for info in z.infolist():
            rel = PurePosixPath(info.filename)
            # Other mesh files beside it (alternate versions) would be found as models too.
            if (info.is_dir() or rel.parent != member.parent or rel == member
                    or rel.suffix.lower() in MESH_SUFFIXES):
                continue
            (dest / rel.name).write_bytes(z.read(info))
    text = source.decode("latin-1")
    if c.rotation:
        text = _rotate_obj(text, c.rotation)
    (dest / "model_normalized.obj").write_bytes(text.encode("latin-1"))


def ac_polygons_only(text: str) -> str:
    """AC3D text without its line surfaces (SURF types 1 and 2), polygons of fewer than 3
    vertices and blank lines, each ``numsurf`` count adjusted. Raises ValueError on a malformed
    surface list."""
    # Blank lines are not part of the format, but real files have them inside surfaces.
    lines = [line for line in text.splitlines(keepends=True) if line.strip()]
    out, i = [], 0
    try:
        while i < len(lines):
            tokens = lines[i].split()
            if not tokens or tokens[0] != "numsurf":
                out.append(lines[i])
                i += 1
                continue
            kept, count = [], 0
            i += 1
            for _ in range(int(tokens[1])):
                start, flags = i, int(lines[i].split()[1], 0)
                while lines[i].split()[0] != "refs":  # "mat n" between SURF and refs
                    i += 1
                refs = int(lines[i].split()[1])
                i += refs + 1
                if flags & 0xF not in (1, 2) and refs >= 3:  # TORCS's strips (type 4) stay
                    kept += lines[start:i]
                    count += 1
            out += [f"numsurf {count}\n", *kept]
    except (IndexError, ValueError):
        raise ValueError(f"line {i + 1}: malformed AC3D surface list") from None
    return "".join(out)


def _read_texture(path: Path):
    """A texture as an RGBA PIL image no larger than the renderer takes (``MAX_TEXTURE``), or
    None when Pillow cannot read it (the parts then keep their material's colour)."""
    from PIL import Image

    try:
        return bounded_texture(Image.open(path).convert("RGBA"), MAX_TEXTURE)
    except (OSError, ValueError):
        return None


def write_ac_model(c: Candidate, root: Path, dest: Path) -> None:
    """Convert an AC3D model with Assimp (the ``assimp-py`` package) into
    ``dest/model_normalized.glb``, with its diffuse colours and the textures Pillow can read."""
    try:
        import assimp_py
    except ImportError:
        raise CorpusError("AC3D models need the assimp-py package: pip install "
                          "'vipc-toolkit[corpus]'") from None
    import trimesh

    path = root / c.file
    # The binding refuses a whole file that has one line among its surfaces, so the lines go
    # first; the copy sits beside the original for its texture paths to resolve.
    polygons = path.with_name(f"{path.stem}-polygons{path.suffix}")
    try:
        polygons.write_text(ac_polygons_only(path.read_text("latin-1")), "latin-1")
    except ValueError as e:
        raise CorpusError(f"{c.file}: {e}") from None
    flags = (assimp_py.Process_Triangulate | assimp_py.Process_PreTransformVertices
             | assimp_py.Process_SortByPType)
    try:
        scene = assimp_py.import_file(str(polygons), flags)
    except Exception as e:  # the binding raises bare RuntimeErrors for bad files
        raise CorpusError(f"{c.file}: Assimp cannot read it ({e})") from None
    # One mesh per texture or colour: aircraft have a hundred parts on one atlas, and a part
    # each would make the renderer upload the atlas a hundred times.
    groups: dict[tuple, list] = {}
    images = {}
    for m in scene.meshes:
        if m.num_indices != 3 * m.num_faces or m.num_faces == 0:
            continue  # lines and points: no surface
        v = np.asarray(m.vertices, np.float64).reshape(-1, 3)
        f = np.asarray(m.indices, np.int64).reshape(-1, 3)
        mat = scene.materials[m.material_index] if scene.materials else {}
        colour = np.clip(np.array(list(mat.get("COLOR_DIFFUSE", [0.7] * 3))[:3] + [1.0]), 0, 1)
        key, uv = ("colour", tuple(np.round(255 * colour).astype(int))), None
        tex = (mat.get("TEXTURES", {}).get(assimp_py.TextureType_DIFFUSE) or [None])[0]
        if tex and m.texcoords and m.num_uv_components[0] == 2:
            if tex not in images:
                images[tex] = _read_texture(path.parent / tex)
            uv = np.asarray(m.texcoords[0], np.float64).reshape(len(v), -1)[:, :2]
            if images[tex] is not None:
                key = ("texture", tex)
        groups.setdefault(key, []).append((v, f, uv))
    meshes = []
    for (kind, value), items in groups.items():
        offsets = np.cumsum([0] + [len(v) for v, _, _ in items])
        v = np.concatenate([v for v, _, _ in items])
        f = np.concatenate([f + o for (_, f, _), o in zip(items, offsets)])
        if kind == "texture":
            visual = trimesh.visual.TextureVisuals(
                uv=np.concatenate([uv for _, _, uv in items]), image=images[value])
        else:
            visual = trimesh.visual.ColorVisuals(
                face_colors=np.tile(np.array([*value], np.uint8), (len(f), 1)))
        meshes.append(trimesh.Trimesh(v, f, visual=visual, process=False))
    if not meshes:
        raise CorpusError(f"{c.file}: no triangles (only lines or points)")
    (dest / "model_normalized.glb").write_bytes(trimesh.Scene(meshes).export(file_type="glb"))
