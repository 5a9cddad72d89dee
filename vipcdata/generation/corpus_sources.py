"""What the corpus's Debian packages offer: the sources, their models as candidates (before the
category table), the catalogs of the Sweet Home 3D libraries and the packages' copyright files."""

from __future__ import annotations

import fnmatch
import hashlib
import re
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

# Every model of these two Sweet Home 3D libraries is the test split, whatever its category.
# (The source that holds them says so: Source.test_libraries.)
TEST_LIBRARIES = ("BlendSwap-CC-0", "BlendSwap-CC-BY")
VAL_FRACTION = 0.1
COPYRIGHT = "usr/share/doc/{package}/copyright"


class CorpusError(ValueError):
    """A corpus that cannot be built, or a model that cannot be converted; the message says
    which input and why."""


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
        test_libraries: the libraries of this package whose models are the test split.
    """

    package: str
    kind: str
    prefix: str
    pattern: str
    short: str
    licence: str
    upstream: str = ""
    test_libraries: tuple[str, ...] = ()


SOURCES = (
    Source("sweethome3d-furniture", "sh3f", "usr/share/sweethome3d/furniture/",
           "usr/share/sweethome3d/furniture/*.sh3f", "sh3d", "stated by each library",
           test_libraries=TEST_LIBRARIES),
    Source("flightgear-data-ai", "ac", "usr/share/games/flightgear/AI/Aircraft/",
           "usr/share/games/flightgear/AI/Aircraft/*/Models/*.ac", "fgai", "GPL-2+"),
    Source("flightgear-data-models", "ac", "usr/share/games/flightgear/Models/Maritime/",
           "usr/share/games/flightgear/Models/Maritime/*/**/*.ac", "fgmar", "GPL-2+"),
    Source("torcs-data", "ac", "usr/share/games/torcs/cars/",
           "usr/share/games/torcs/cars/*/*.acc", "torcs", "GPL-2+ or Free Art License",
           upstream="data/cars/models/"),
)
# What a test-only build fetches: the packages that hold the test libraries.
TEST_SOURCES = tuple(s for s in SOURCES if s.test_libraries)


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
        if any(self.package == s.package and self.library in s.test_libraries
               for s in TEST_SOURCES):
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


def list_candidates(root: Path, sources: tuple[Source, ...] = SOURCES) -> list[Candidate]:
    """Every model of each of ``sources``, extracted under ``root/<package>/``, in the order of
    ``sources`` (then by file, then as each catalog lists them)."""
    out = []
    for source in sources:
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
