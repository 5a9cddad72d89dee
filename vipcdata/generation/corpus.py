"""The open corpus: openly licensed real meshes from Debian packages, in the ShapeNetCore v2
layout, with fixed splits, a manifest of sources and licences, and contact sheets.

``vipc corpus --out corpus/`` fetches the packages of :data:`SOURCES` with apt, lists their
models, maps each to a ViPC category through the reviewed table ``corpus_categories.tsv``
(beside this module), and writes ``<out>/<synset>/<model>/models/model_normalized.{obj,glb}``.
``vipc generate --meshes <out>`` reads that tree like ShapeNetCore v2. The test split is fixed in
advance (:data:`TEST_LIBRARIES`), so no choice made on training data can depend on it.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import re
import shutil
import tempfile
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from .. import layout
from ..layout import ObjectKey
from .debs import DebError, extract_data, fetch_deb
from .meshes import MAX_TEXTURE, MESH_SUFFIXES

SCHEMA_VERSION = 1
# Bumped whenever write_sh3f_model or write_ac_model writes other bytes, so a rebuild redoes
# the models an older converter wrote.
CONVERTER_VERSION = 3
MAPPING_FILE = Path(__file__).with_name("corpus_categories.tsv")
# Every model of these two Sweet Home 3D libraries is the test split, whatever its category.
TEST_LIBRARIES = ("BlendSwap-CC-0", "BlendSwap-CC-BY")
VAL_FRACTION = 0.1
SPLITS = ("train", "val", "test")
EXCLUDE = "exclude"
COPYRIGHT = "usr/share/doc/{package}/copyright"


@dataclass(frozen=True)
class Source:
    """One Debian package of the corpus.

    Attributes:
        package: Debian package name.
        kind: ``"sh3f"`` (Sweet Home 3D furniture libraries: zip files of OBJ models with a
            catalog) or ``"ac"`` (AC3D models, one per folder matched by ``pattern``).
        prefix: the package paths to extract (they hold the models and their textures).
        pattern: glob, relative to the extracted tree, of the model files.
        short: prefix of the model ids in the output tree.
        licence: the package's licence in short. Each AC3D model's own comes from the package's
            copyright file (:func:`dep5_licence`); a Sweet Home 3D library states its own in its
            catalog.
        upstream: the path that ``prefix`` has in the copyright file's ``Files:`` patterns
            (the upstream source tree), where it differs.
    """

    package: str
    kind: str
    prefix: str
    pattern: str
    short: str
    licence: str
    upstream: str = ""


SOURCES = (
    Source("sweethome3d-furniture", "sh3f", "usr/share/sweethome3d/furniture/",
           "usr/share/sweethome3d/furniture/*.sh3f", "sh3d", "stated by each library"),
    Source("flightgear-data-ai", "ac", "usr/share/games/flightgear/AI/Aircraft/",
           "usr/share/games/flightgear/AI/Aircraft/*/Models/*.ac", "fgai", "GPL-2+"),
    Source("flightgear-data-models", "ac", "usr/share/games/flightgear/Models/Maritime/",
           "usr/share/games/flightgear/Models/Maritime/*/**/*.ac", "fgmar", "GPL-2+"),
    Source("torcs-data", "ac", "usr/share/games/torcs/cars/",
           "usr/share/games/torcs/cars/*/*.acc", "torcs", "GPL-2+ or Free Art License",
           upstream="data/cars/models/"),
)


class CorpusError(ValueError):
    """A corpus that cannot be built; the message says which input and why."""


@dataclass(frozen=True)
class Candidate:
    """One model a package offers, before the category table is applied.

    Attributes:
        key: ``<package>/<library>/<id>``, the table's key (stable across package versions).
        name: the catalog's name of the model, or the file's stem.
        library: a Sweet Home 3D library, or the model's folder in the package.
        model_id: its folder name in the output tree (safe characters only).
        file: the ``.sh3f`` or the ``.ac`` file it comes from.
        member: its OBJ inside the ``.sh3f`` zip ("" for AC3D).
        rotation: 9 floats, row-major, the catalog's model rotation (Sweet Home 3D), or ().
        size_cm: (width, height, depth) the catalog states, or ().
        licence, creator: as the source states them.
    """

    key: str
    name: str
    package: str
    library: str
    model_id: str
    file: str
    member: str = ""
    rotation: tuple = ()
    size_cm: tuple = ()
    licence: str = ""
    creator: str = ""

    @property
    def split(self) -> str:
        """``test`` for the fixed test libraries; otherwise ``val`` for a seeded tenth of the
        rest (by a hash of the key, so adding models never moves others) or ``train``."""
        if self.package == "sweethome3d-furniture" and self.library in TEST_LIBRARIES:
            return "test"
        h = int.from_bytes(hashlib.sha256(f"val/{self.key}".encode()).digest()[:8], "little")
        return "val" if h / 2.0**64 < VAL_FRACTION else "train"


def _safe_id(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def parse_catalog(text: str) -> tuple[dict, dict[str, dict]]:
    """A Sweet Home 3D ``PluginFurnitureCatalog.properties``: (library header, {index: fields})."""
    header, items = {}, {}
    for line in text.splitlines():
        if line.startswith("#") or "=" not in line:
            continue
        field, value = line.split("=", 1)
        if "#" in field:
            name, index = field.split("#", 1)
            items.setdefault(index, {})[name] = value.strip()
        else:
            header[field] = value.strip()
    return header, items


def _unescape(value: str) -> str:
    # Java properties escape non-ASCII characters as \\uXXXX
    return re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), value)


def sh3f_candidates(path: Path, root: Path) -> list[Candidate]:
    """The models of one ``.sh3f`` library (doors, windows and staircases are not objects)."""
    library = Path(path).stem
    try:
        with zipfile.ZipFile(path) as z:
            text = z.read("PluginFurnitureCatalog.properties").decode("latin-1")
    except (zipfile.BadZipFile, KeyError, OSError) as e:
        raise CorpusError(f"{path}: not a readable furniture library ({e})") from None
    header, items = parse_catalog(text)
    out = []
    for fields in items.values():
        model = fields.get("model", "")
        if not model or fields.get("doorOrWindow") == "true":
            continue
        ident = fields.get("id", model).split("#")[-1]
        rotation = tuple(float(x) for x in fields.get("modelRotation", "").split())
        try:
            size = tuple(float(fields[k]) for k in ("width", "height", "depth"))
        except (KeyError, ValueError):
            size = ()
        out.append(Candidate(
            key=f"sweethome3d-furniture/{library}/{ident}", name=_unescape(fields.get("name", ident)),
            package="sweethome3d-furniture", library=library,
            model_id=f"sh3d-{_safe_id(library)}-{_safe_id(ident)}",
            file=str(Path(path).relative_to(root)), member=model.lstrip("/"),
            rotation=rotation if len(rotation) == 9 else (), size_cm=size,
            licence=_unescape(header.get("license", "")), creator=_unescape(fields.get("creator", ""))))
    return out


def dep5_licence(text: str, path: str) -> str:
    """The licence a machine-readable Debian copyright file gives ``path`` (an upstream path):
    that of the last ``Files:`` stanza with a matching pattern, as the format specifies; ""
    when none matches."""
    found = ""
    for stanza in re.split(r"\n\s*\n", text):
        fields, name = {}, None
        for line in stanza.splitlines():
            if line[:1].isspace() and name:
                fields[name] += " " + line.strip()
            elif ":" in line:
                name, value = line.split(":", 1)
                fields[name] = value.strip()
        if "Files" in fields and "License" in fields and any(
                fnmatch.fnmatchcase(path, pattern) for pattern in fields["Files"].split()):
            found = fields["License"].split()[0]
    return found


def ac_candidates(source: Source, root: Path, copyright_text: str = "") -> list[Candidate]:
    """One AC3D model per folder: the largest file (the most detailed of its variants), with the
    licence ``copyright_text`` (the package's copyright file) gives it."""
    by_folder: dict[str, list[Path]] = {}
    for p in sorted(root.glob(source.pattern)):
        rel = p.relative_to(root / source.prefix)
        by_folder.setdefault(rel.parts[0] if len(rel.parts) > 1 else rel.stem, []).append(p)
    out = []
    for folder, files in sorted(by_folder.items()):
        for f in (files if source.package == "flightgear-data-models" else
                  [max(files, key=lambda q: (q.stat().st_size, q.name))]):
            ident = f.stem
            upstream = source.upstream + str(f.relative_to(root / source.prefix))
            out.append(Candidate(
                key=f"{source.package}/{folder}/{ident}", name=ident, package=source.package,
                library=folder, model_id=f"{source.short}-{_safe_id(folder)}-{_safe_id(ident)}",
                file=str(f.relative_to(root)),
                licence=dep5_licence(copyright_text, upstream) or source.licence))
    return out


def read_mapping(path: Path = MAPPING_FILE) -> dict[str, tuple[str, str]]:
    """The category table: {key: (category name or ``exclude``, note)}. Keys absent from it are
    models of no ViPC category."""
    mapping = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#") or line.startswith("key\t"):
            continue
        cols = line.split("\t")
        if len(cols) < 2:
            raise CorpusError(f"{path}:{n}: expected key<TAB>category[<TAB>note]")
        key, category = cols[0].strip(), cols[1].strip()
        if category != EXCLUDE and category not in layout.SYNSETS:
            raise CorpusError(f"{path}:{n}: unknown category {category!r}")
        if key in mapping:
            raise CorpusError(f"{path}:{n}: {key} appears twice")
        mapping[key] = (category, cols[2].strip() if len(cols) > 2 else "")
    return mapping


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
        image = Image.open(path).convert("RGBA")
    except (OSError, ValueError):
        return None
    if max(image.size) > MAX_TEXTURE:
        f = MAX_TEXTURE / max(image.size)
        image = image.resize((max(1, round(image.width * f)), max(1, round(image.height * f))))
    return image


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


def list_candidates(root: Path) -> list[Candidate]:
    """Every model of every source extracted under ``root/<package>/``."""
    out = []
    for source in SOURCES:
        base = root / source.package
        if source.kind == "sh3f":
            for path in sorted(base.glob(source.pattern)):
                out += [Candidate(**{**asdict(c), "file": f"{source.package}/{c.file}"})
                        for c in sh3f_candidates(path, base)]
        else:
            copyright_file = base / COPYRIGHT.format(package=source.package)
            text = copyright_file.read_text() if copyright_file.is_file() else ""
            out += [Candidate(**{**asdict(c), "file": f"{source.package}/{c.file}"})
                    for c in ac_candidates(source, base, text)]
    return out


@dataclass
class CorpusSummary:
    """What a build wrote: models per split and category, and the models it left out."""

    models: list[dict]
    excluded: list[dict]

    def line(self) -> str:
        counts = {s: sum(m["split"] == s for m in self.models) for s in SPLITS}
        return (f"{len(self.models)} models ({', '.join(f'{v} {k}' for k, v in counts.items())}); "
                f"{len(self.excluded)} left out (exclusions.tsv)")


def _atomic_text(path: Path, text: str) -> None:
    layout.atomic_write_bytes(path, text.encode())


def build_corpus(out: Path, debs: Path | None = None, mapping: Path = MAPPING_FILE,
                 views: int = 24, progress: bool = True, log=print) -> CorpusSummary:
    """Fetch the packages, extract their models and write the corpus under ``out``.

    Writes, besides the model folders: ``corpus.json`` (the manifest: packages with version and
    sha256, and per model its key, name, category, split, source, licence, creator and the
    sha256 of its source file), ``splits/{train,val,test}_list.txt`` (ViPC list files over
    ``views`` views, for ``vipc shard --split-lists``), ``exclusions.tsv`` (every model left
    out, with the reason). A model folder is moved into place whole, so a rerun skips the
    models already written and an interrupted build leaves no half model.
    """
    from tqdm import tqdm

    out = Path(out)
    debs = Path(debs) if debs else out / ".debs"
    table = read_mapping(mapping)
    out.mkdir(parents=True, exist_ok=True)
    packages = []
    with tempfile.TemporaryDirectory(dir=out, prefix=".extract-") as tmp:
        root = Path(tmp)
        for source in SOURCES:
            try:
                deb = fetch_deb(source.package, debs)
                extract_data(deb.path, root / source.package,
                             (source.prefix, COPYRIGHT.format(package=source.package)))
            except DebError as e:
                raise CorpusError(str(e)) from None
            packages.append({"package": deb.package, "version": deb.version,
                             "deb_sha256": deb.sha256, "licence": source.licence})
            log(f"{deb.package} {deb.version}: extracted")
        candidates = list_candidates(root)
        models, excluded = [], []
        work = out / ".work"
        shutil.rmtree(work, ignore_errors=True)
        # Test models first, so a copy of one in another library is found and left out.
        candidates.sort(key=lambda c: c.split != "test")
        seen: dict[str, str] = {}  # source sha256 -> key of the model kept with it
        bar = tqdm(candidates, unit="model", desc="corpus", disable=not progress,
                   dynamic_ncols=True)
        for c in bar:
            category, note = table.get(c.key, (None, ""))
            if category is None or category == EXCLUDE:
                reason = ((note or "not one of the ViPC categories") if category is None
                          else f"ambiguous: {note}")
                excluded.append({"key": c.key, "name": c.name, "reason": reason})
                continue
            digest = hashlib.sha256(source_bytes(c, root)).hexdigest()
            if digest in seen:
                excluded.append({"key": c.key, "name": c.name,
                                 "reason": f"the same mesh file as {seen[digest]}"})
                continue
            seen[digest] = c.key
            synset = layout.SYNSETS[category]
            final = out / synset / c.model_id / "models"
            record = {"synset": synset, "model": c.model_id, "category": category,
                      "split": c.split, **{k: v for k, v in asdict(c).items()
                                           if k in ("key", "name", "package", "library",
                                                    "licence", "creator")},
                      "source_file": c.file + (f"!{c.member}" if c.member else "")}
            record.update(sha256=digest, converter=CONVERTER_VERSION)
            existing = final.parent / "source.json"
            previous = json.loads(existing.read_text()) if existing.is_file() else None
            if previous is None or any(previous.get(k) != record[k] for k in ("sha256", "converter")):
                staging = work / c.model_id / "models"
                staging.mkdir(parents=True)
                try:
                    (write_sh3f_model if c.member else write_ac_model)(c, root, staging)
                except Exception as e:  # noqa: BLE001 - third-party readers on untrusted files
                    reason = str(e) if isinstance(e, CorpusError) else \
                        f"{c.file}: cannot convert it ({type(e).__name__}: {e})"
                    excluded.append({"key": c.key, "name": c.name, "reason": reason})
                    bar.write(f"left out: {reason}")
                    shutil.rmtree(work / c.model_id)
                    continue
                _atomic_text(staging.parent / "source.json", json.dumps(record, indent=1) + "\n")
                final.parent.parent.mkdir(parents=True, exist_ok=True)
                shutil.rmtree(final.parent, ignore_errors=True)
                (work / c.model_id).rename(final.parent)
            elif previous != record:  # the same mesh; its name, licence or split changed
                _atomic_text(existing, json.dumps(record, indent=1) + "\n")
            models.append(record)
        shutil.rmtree(work, ignore_errors=True)
    # Models an earlier build wrote that this one leaves out (a changed table) must go, or
    # `vipc generate --meshes` would still find them.
    kept = {(m["synset"], m["model"]) for m in models}
    for stale in out.glob("*/*/source.json"):
        if (stale.parent.parent.name, stale.parent.name) not in kept:
            shutil.rmtree(stale.parent)
    for split in SPLITS:
        keys = sorted(ObjectKey(m["synset"], m["model"]) for m in models if m["split"] == split)
        (out / "splits").mkdir(exist_ok=True)
        _atomic_text(out / "splits" / f"{split}_list.txt",
                     layout.list_text((k, v) for k in keys for v in range(views)))
    _atomic_text(out / "exclusions.tsv", "key\tname\treason\n" + "".join(
        f"{e['key']}\t{e['name']}\t{e['reason']}\n" for e in excluded))
    manifest = {"schema_version": SCHEMA_VERSION, "test_libraries": list(TEST_LIBRARIES),
                "packages": packages, "models": models}
    _atomic_text(out / "corpus.json", json.dumps(manifest, indent=1) + "\n")
    summary = CorpusSummary(models, excluded)
    log(summary.line())
    return summary


def test_keys(corpus: Path) -> set[ObjectKey]:
    """The test split's objects of a built corpus (from its manifest)."""
    manifest = json.loads((Path(corpus) / "corpus.json").read_text())
    return {ObjectKey(m["synset"], m["model"]) for m in manifest["models"] if m["split"] == "test"}


def category_sheets(corpus: Path, tree: Path, out: Path, columns: int = 8,
                    cell: int = 160) -> list[Path]:
    """One contact sheet per category, ``out/<category>.png``: the first render of each of the
    corpus's models in the generated ``tree``, captioned with its catalog name (``*`` marks the
    test split). This is the picture the category table is reviewed on. Models the tree lacks
    (refused by ``vipc generate``) are drawn as an empty tile captioned ``not generated``."""
    import cv2

    from ..drawing import BG, labelled_cell, stack_rows, write_sheet

    manifest = json.loads((Path(corpus) / "corpus.json").read_text())
    by_category: dict[str, list[dict]] = {}
    for m in manifest["models"]:
        by_category.setdefault(m["category"], []).append(m)
    written = []
    for category, models in sorted(by_category.items()):
        tiles = []
        for m in sorted(models, key=lambda m: (m["split"] != "test", m["name"].lower())):
            path = layout.image_path(tree, ObjectKey(m["synset"], m["model"]), 0)
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            label = ("*" if m["split"] == "test" else "") + m["name"][:18]
            if img is None:
                img, label = np.full((cell, cell, 3), BG, np.uint8), f"{label[:8]}: not generated"
            elif img.ndim == 3 and img.shape[2] == 4:  # BGRA over the sheet's grey
                a = img[..., 3:] / 255.0
                img = np.round(img[..., 2::-1] * a + BG * (1 - a)).astype(np.uint8)
            else:
                img = img[..., ::-1]
            tiles.append(labelled_cell(img, label, cell))
        tiles += [np.full_like(tiles[0], 255)] * (-len(tiles) % columns)
        rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
        path = Path(out) / f"{category}.png"
        write_sheet(path, stack_rows(rows))
        written.append(path)
    return written
