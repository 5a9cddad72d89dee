"""The open corpus: openly licensed real meshes from Debian packages, in the ShapeNetCore v2
layout, with fixed splits, a manifest of sources and licences, and contact sheets.

``vipc corpus --out corpus/`` fetches the packages of :data:`SOURCES` with apt, lists their
models (:mod:`.corpus_sources`), maps each to a ViPC category through the reviewed table
``corpus_categories.tsv`` (beside this module), converts it (:mod:`.corpus_convert`) and writes ``<out>/<synset>/<model>/models/model_normalized.{obj,glb}``.
``vipc generate --meshes <out>`` reads that tree like ShapeNetCore v2. The test split is fixed in
advance (:data:`TEST_LIBRARIES`), so no choice made on training data can depend on it.
``vipc corpus --test-only`` builds that split alone, from the one package that holds it.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import layout
from ..layout import ObjectKey
from .corpus_convert import source_bytes, write_ac_model, write_sh3f_model
from .corpus_sources import (COPYRIGHT, SOURCES, TEST_LIBRARIES, TEST_SOURCES, Candidate,
                             CorpusError, list_candidates)
from .debs import DebError, extract_data, fetch_deb
from .generate import GenerateConfig

SCHEMA_VERSION = 1
# Bumped whenever write_sh3f_model or write_ac_model writes other bytes, so a rebuild redoes
# the models an older converter wrote.
CONVERTER_VERSION = 3
MAPPING_FILE = Path(__file__).with_name("corpus_categories.tsv")
SPLITS = ("train", "val", "test")
EXCLUDE = "exclude"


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


@dataclass
class CorpusSummary:
    """What a build wrote: models per split and category, and the models it left out."""

    models: list[dict]
    excluded: list[dict]
    splits: tuple[str, ...] = SPLITS  # the splits built

    def line(self) -> str:
        counts = {s: sum(m["split"] == s for m in self.models) for s in self.splits}
        return (f"{len(self.models)} models ({', '.join(f'{v} {k}' for k, v in counts.items())}); "
                f"{len(self.excluded)} left out (exclusions.tsv)")


def _atomic_text(path: Path, text: str) -> None:
    layout.atomic_write_bytes(path, text.encode())


def _write_model(c: Candidate, root: Path, work: Path, folder: Path, record: dict) -> str | None:
    """Convert ``c`` in ``work`` and move it to ``folder`` (``<out>/<synset>/<model>``) whole,
    with its ``source.json``; the reason it cannot be converted, or None."""
    staging = work / c.model_id
    (staging / "models").mkdir(parents=True)
    try:
        (write_sh3f_model if c.member else write_ac_model)(c, root, staging / "models")
    except Exception as e:  # noqa: BLE001 - third-party readers on untrusted files
        shutil.rmtree(staging)
        reason = str(e) if isinstance(e, CorpusError) else \
            f"{c.file}: cannot convert it ({type(e).__name__}: {e})"
        # readers name the files they fail on; the extraction folder's name is random, and
        # exclusions.tsv must be the same bytes in every build
        return reason.replace(f"{root}/", "")
    _atomic_text(staging / "source.json", json.dumps(record, indent=1) + "\n")
    folder.parent.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(folder, ignore_errors=True)
    staging.rename(folder)
    return None


def _full_build_model(out: Path) -> Path | None:
    """A train or val model folder that an earlier full build wrote under ``out``, or None."""
    for record in sorted(out.glob("*/*/source.json")):
        if not record.parts[-3].startswith(".") and \
                json.loads(record.read_text()).get("split") != "test":
            return record.parent
    return None


def build_corpus(out: Path, debs: Path | None = None, mapping: Path = MAPPING_FILE,
                 views: int = GenerateConfig.views, test_only: bool = False,
                 progress: bool = True, log=print) -> CorpusSummary:
    """Fetch the packages, extract their models and write the corpus under ``out``.

    Writes, besides the model folders: ``corpus.json`` (the manifest: the splits built,
    packages with version and sha256, and per model its key, name, category, split, source,
    licence, creator and the sha256 of its source file), ``splits/<split>_list.txt`` per split
    built (ViPC list files over ``views`` views, for ``vipc shard --split-lists``),
    ``exclusions.tsv`` (every model left out, with the reason). A model folder is moved into
    place whole, so a rerun skips the models already written and an interrupted build leaves
    no half model.

    ``test_only`` fetches only the packages of :data:`TEST_SOURCES` and writes only the test
    split: the same model folders, records and ``test_list.txt``, byte for byte, as a full
    build (test models are processed first in both, and no other package can change them);
    ``corpus.json`` says ``"splits": ["test"]``, lists the packages fetched and the test
    models; there is no train or val list. It refuses a folder that holds train or val models
    (a full build), which it would delete; a full build over a test-only one completes it.
    """
    from tqdm import tqdm

    out = Path(out)
    debs = Path(debs) if debs else out / ".debs"
    table = read_mapping(mapping)
    sources, splits = (TEST_SOURCES, ("test",)) if test_only else (SOURCES, SPLITS)
    if test_only and (full := _full_build_model(out)) is not None:
        raise CorpusError(f"{out}: holds a full build (train/val models such as "
                          f"{full.relative_to(out)}), which a test-only build would delete; use "
                          f"its test split as it is (the same bytes) or build into another folder")
    out.mkdir(parents=True, exist_ok=True)
    packages = []
    with tempfile.TemporaryDirectory(dir=out, prefix=".extract-") as tmp:
        root = Path(tmp)
        for source in sources:
            try:
                deb = fetch_deb(source.package, debs)
                extract_data(deb.path, root / source.package,
                             (source.prefix, COPYRIGHT.format(package=source.package)))
            except DebError as e:
                raise CorpusError(str(e)) from None
            packages.append({"package": deb.package, "version": deb.version,
                             "deb_sha256": deb.sha256, "licence": source.licence})
            log(f"{deb.package} {deb.version}: extracted")
        # The test candidates come in the same order in both builds (which copy of a mesh is
        # kept depends on it): TEST_SOURCES keeps the order of SOURCES, the sort below is stable.
        candidates = [c for c in list_candidates(root, sources) if c.split in splits]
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
            record = {"synset": synset, "model": c.model_id, "category": category,
                      "split": c.split, **{k: v for k, v in asdict(c).items()
                                           if k in ("key", "name", "package", "library",
                                                    "licence", "creator")},
                      "source_file": c.file + (f"!{c.member}" if c.member else ""),
                      "sha256": digest, "converter": CONVERTER_VERSION}
            folder = out / synset / c.model_id
            previous = json.loads((folder / "source.json").read_text()) \
                if (folder / "source.json").is_file() else None
            if previous is None or any(previous.get(k) != record[k] for k in ("sha256", "converter")):
                reason = _write_model(c, root, work, folder, record)  # new, or a new version
                if reason:
                    excluded.append({"key": c.key, "name": c.name, "reason": reason})
                    bar.write(f"left out: {reason}")
                    del seen[digest]  # a copy elsewhere may still convert
                    continue
            elif previous != record:  # the same mesh; its name, licence or split changed
                _atomic_text(folder / "source.json", json.dumps(record, indent=1) + "\n")
            models.append(record)
        shutil.rmtree(work, ignore_errors=True)
    # Models an earlier build wrote that this one leaves out (a changed table) must go, or
    # `vipc generate --meshes` would still find them.
    kept = {(m["synset"], m["model"]) for m in models}
    for stale in out.glob("*/*/source.json"):
        if (stale.parent.parent.name, stale.parent.name) not in kept:
            shutil.rmtree(stale.parent)
    (out / "splits").mkdir(exist_ok=True)
    for split in SPLITS:
        path = out / "splits" / f"{split}_list.txt"
        if split not in splits:
            path.unlink(missing_ok=True)  # a list must not outlive its models
            continue
        keys = sorted(ObjectKey(m["synset"], m["model"]) for m in models if m["split"] == split)
        _atomic_text(path, layout.list_text((k, v) for k in keys for v in range(views)))
    _atomic_text(out / "exclusions.tsv", "key\tname\treason\n" + "".join(
        f"{e['key']}\t{e['name']}\t{e['reason']}\n" for e in excluded))
    manifest = {"schema_version": SCHEMA_VERSION, "splits": list(splits),
                "test_libraries": list(TEST_LIBRARIES), "packages": packages, "models": models}
    _atomic_text(out / "corpus.json", json.dumps(manifest, indent=1) + "\n")
    summary = CorpusSummary(models, excluded, splits)
    log(summary.line())
    return summary


def split_keys(corpus: Path, split: str) -> set[ObjectKey]:
    """The objects of one split of a built corpus (from its manifest)."""
    manifest = json.loads((Path(corpus) / "corpus.json").read_text())
    return {ObjectKey(m["synset"], m["model"]) for m in manifest["models"] if m["split"] == split}


SHEET_CELL = 160  # tile size of the contact sheets, in pixels


def category_sheets(corpus: Path, tree: Path, out: Path, columns: int = 8,
                    cell: int = SHEET_CELL) -> list[Path]:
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
            label = ("*" if m["split"] == "test" else "") + m["name"][:cell // 8]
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
