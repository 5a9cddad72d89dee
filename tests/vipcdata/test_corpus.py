"""The open corpus builder (vipcdata.generation.corpus, debs) on fixture packages built here:
Debian archives holding a Sweet Home 3D library and AC3D models, like the real ones."""

import hashlib
import io
import json
import shutil
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from vipcdata import layout
from vipcdata.cli import main as vipc
from vipcdata.generation import corpus, corpus_convert, corpus_sources, debs as debs_module
from vipcdata.generation.debs import DebError, extract_data, fetch_deb

SH3D = "usr/share/sweethome3d/furniture/"
TORCS = "usr/share/games/torcs/cars/"

# A quad with a red material: the smallest AC3D file with a surface.
AC_QUAD = """AC3Db
MATERIAL "red" rgb 1 0 0  amb 0.2 0.2 0.2  emis 0 0 0  spec 0.5 0.5 0.5  shi 10  trans 0
OBJECT world
kids 1
OBJECT poly
name "body"
numvert 4
0 0 0
2 0 0
2 1 0
0 1 0
numsurf 1
SURF 0x10
mat 0
refs 4
0 0 0
1 1 0
2 1 1
3 0 1
kids 0
"""
# Lines only (SURF type 2 is a line): nothing to sample a surface from.
AC_LINES = AC_QUAD.replace("SURF 0x10", "SURF 0x12")
# The quad and a line, as aircraft models have them (antennas, wires): Assimp's binding refuses
# the whole file unless the line goes.
AC_MIXED = AC_QUAD.replace("numsurf 1", "numsurf 2").replace(
    "kids 0", "SURF 0x02\nmat 0\nrefs 2\n0 0 0\n2 0 0\nkids 0")


def ar_archive(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    out.write(b"!<arch>\n")
    for name, data in members.items():
        header = f"{name + '/':<16}{0:<12}{0:<6}{0:<6}{'100644':<8}{len(data):<10}`\n"
        out.write(header.encode("ascii") + data + (b"\n" if len(data) % 2 else b""))
    return out.getvalue()


def tar_xz(files: dict[str, bytes], links: dict[str, str] = {}) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:xz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo("./" + name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        for name, target in links.items():
            info = tarfile.TarInfo("./" + name)
            info.type, info.linkname = tarfile.SYMTYPE, target
            tar.addfile(info)
    return buf.getvalue()


def write_deb(folder: Path, package: str, version: str, files: dict[str, bytes],
              links: dict[str, str] = {}) -> Path:
    path = folder / f"{package}_{version.replace(':', '%3a')}_all.deb"
    path.write_bytes(ar_archive({"debian-binary": b"2.0\n", "control.tar.xz": tar_xz({}),
                                 "data.tar.xz": tar_xz(files, links)}))
    return path


def cube_obj(scale: float = 1.0) -> bytes:
    m = trimesh.creation.box((scale, 2 * scale, 0.5 * scale))
    lines = ["mtllib model.mtl", "usemtl wood"]
    lines += [f"v {x:.6g} {y:.6g} {z:.6g}" for x, y, z in m.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces]
    return ("\n".join(lines) + "\n").encode()


def scale_of(ident: str) -> float:
    return 1 + sum(map(ord, ident)) / 1000  # a different mesh file per model


def sh3f(items: list[dict], licence: str, extra: dict[str, bytes] = {}) -> bytes:
    """A furniture library: a catalog and one folder per model (OBJ, MTL and an alternate OBJ)."""
    lines = [f"license={licence}"]
    files = dict(extra)
    for n, item in enumerate(items, 1):
        folder = item["id"]
        for k, v in {"id": f"lib#{item['id']}", "name": item["name"], "model": f"/{folder}/model.obj",
                     "width": "50", "height": "90", "depth": "40",
                     "creator": "Someone", **item.get("fields", {})}.items():
            lines.append(f"{k}#{n}={v}")
        files[f"{folder}/model.obj"] = item.get("obj", cube_obj(scale_of(item["id"])))
        files[f"{folder}/model.mtl"] = b"newmtl wood\nKd 0.6 0.4 0.2\n"
        files[f"{folder}/model_lowpoly.obj"] = cube_obj(0.5)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("PluginFurnitureCatalog.properties", "\n".join(lines) + "\n")
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


@pytest.fixture(autouse=True)
def no_apt(monkeypatch):
    """fetch_deb runs `apt-get download` for a package its folder lacks: here that fails the
    test instead of reaching the network."""
    def refuse(cmd, *args, **kwargs):
        raise AssertionError(f"tried to run {cmd}")
    monkeypatch.setattr(debs_module.subprocess, "run", refuse)


@pytest.fixture
def fixture_debs(tmp_path):
    """Four packages named like the corpus's sources, with a few models each, and their table."""
    debs = tmp_path / "debs"
    debs.mkdir()
    twin = cube_obj(1.3)  # the same file in a test library and in a training library
    write_deb(debs, "sweethome3d-furniture", "1.8-1", {
        SH3D + "Contributions.sh3f": sh3f([
            {"id": "chair1", "name": "Office chair"},
            {"id": "lamp1", "name": "Floor lamp", "fields": {"modelRotation": "1 0 0 0 0 1 0 -1 0"}},
            {"id": "shelf1", "name": "Shelf or cabinet"},
            {"id": "plant1", "name": "Plant"},
            {"id": "door1", "name": "Door", "fields": {"doorOrWindow": "true"}},
            {"id": "copy1", "name": "Armchair copy", "obj": twin}], "CC-BY 3.0"),
        SH3D + "BlendSwap-CC-0.sh3f": sh3f([{"id": "arm1", "name": "Armchair", "obj": twin},
                                           {"id": "sofa1", "name": "Sofa"}], "CC0"),
        # the same file in the other test library: which copy is kept depends on the order
        SH3D + "BlendSwap-CC-BY.sh3f": sh3f([{"id": "arm2", "name": "Armchair again", "obj": twin},
                                            {"id": "plant2", "name": "Plant"}], "CC-BY 3.0"),
    })
    write_deb(debs, "torcs-data", "1.3.7+dfsg-5", {
        TORCS + "car1/car1.acc": AC_MIXED.encode(),
        TORCS + "car1/car1-lod.acc": AC_QUAD.encode()[:200] + b"\n",  # smaller variant: not taken
        TORCS + "wire/wire.acc": AC_LINES.encode(),
        "usr/share/doc/torcs-data/copyright": (
            "Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/\n\n"
            "Files: *\nCopyright: 2000, Someone\nLicense: GPL-2+\n\n"
            "Files: data/tracks/*\n       data/cars/models/car1/*\nCopyright: 2002, Other\n"
            "License: Free-Art-License\n\nLicense: GPL-2+\n text of it\n").encode(),
    })
    write_deb(debs, "flightgear-data-ai", "1:2020.3.16+dfsg-1", {})
    write_deb(debs, "flightgear-data-models", "1:2020.3.16+dfsg-1", {})
    table = tmp_path / "categories.tsv"
    table.write_text("key\tcategory\tnote\n"
                     "sweethome3d-furniture/Contributions/chair1\tchair\t\n"
                     "sweethome3d-furniture/Contributions/lamp1\tlamp\t\n"
                     "sweethome3d-furniture/Contributions/shelf1\texclude\tshelf or cabinet?\n"
                     "sweethome3d-furniture/Contributions/copy1\tchair\t\n"
                     "sweethome3d-furniture/BlendSwap-CC-0/arm1\tchair\t\n"
                     "sweethome3d-furniture/BlendSwap-CC-0/sofa1\tsofa\t\n"
                     "sweethome3d-furniture/BlendSwap-CC-BY/arm2\tchair\t\n"
                     "torcs-data/car1/car1\tcar\t\n"
                     "torcs-data/wire/wire\tcar\t\n")
    return debs, table


def test_build_corpus_layout_manifest_and_exclusions(tmp_path, fixture_debs):
    debs, table = fixture_debs
    out = tmp_path / "corpus"
    summary = corpus.build_corpus(out, debs, table, views=2, progress=False, log=lambda m: None)
    manifest = json.loads((out / "corpus.json").read_text())
    models = {m["key"]: m for m in manifest["models"]}
    assert set(models) == {"sweethome3d-furniture/Contributions/chair1",
                           "sweethome3d-furniture/Contributions/lamp1",
                           "sweethome3d-furniture/BlendSwap-CC-0/arm1",
                           "sweethome3d-furniture/BlendSwap-CC-0/sofa1", "torcs-data/car1/car1"}
    assert len(summary.models) == 5
    chair = models["sweethome3d-furniture/Contributions/chair1"]
    assert (chair["synset"], chair["licence"], chair["creator"]) == ("03001627", "CC-BY 3.0", "Someone")
    assert chair["sha256"] == hashlib.sha256(cube_obj(scale_of("chair1"))).hexdigest()
    assert {p["package"]: p["version"] for p in manifest["packages"]}["flightgear-data-ai"] == \
        "1:2020.3.16+dfsg-1"
    # an AC3D model's licence: the last stanza of its package's copyright file that matches it
    assert models["torcs-data/car1/car1"]["licence"] == "Free-Art-License"
    folder = out / "03001627" / chair["model"] / "models"
    # the model's material and texture files come along, its alternate mesh does not
    assert sorted(p.name for p in folder.iterdir()) == ["model.mtl", "model_normalized.obj"]
    reasons = {e["key"]: e["reason"] for e in summary.excluded}
    assert reasons["sweethome3d-furniture/Contributions/shelf1"] == "ambiguous: shelf or cabinet?"
    assert reasons["sweethome3d-furniture/Contributions/plant1"] == "not one of the ViPC categories"
    assert reasons["sweethome3d-furniture/Contributions/copy1"] == \
        "the same mesh file as sweethome3d-furniture/BlendSwap-CC-0/arm1"
    # a file of lines only: refused with the package path of the file
    assert reasons["torcs-data/wire/wire"].startswith(f"torcs-data/{TORCS}wire/wire.acc: ")
    assert "door1" not in " ".join(reasons)  # doors and windows are not objects at all
    listed = (out / "exclusions.tsv").read_text().splitlines()
    assert len(listed) == 1 + len(summary.excluded)
    assert ".extract-" not in "".join(listed)  # no random folder name: rebuilds are the same bytes
    # the fixed test split: every BlendSwap model, and only those
    test = {k.model for k, _ in layout.read_list(out / "splits" / "test_list.txt")}
    assert test == {models[k]["model"] for k in models if "BlendSwap" in k}
    assert {m["split"] for k, m in models.items() if "BlendSwap" not in k} <= {"train", "val"}
    assert len(layout.read_list(out / "splits" / "test_list.txt")) == 2 * len(test)
    assert corpus.split_keys(out, "test") == {layout.ObjectKey(m["synset"], m["model"])
                                     for m in models.values() if m["split"] == "test"}


def quiet(message):
    pass


def only_test_debs(debs: Path, tmp_path: Path) -> Path:
    """A folder holding copies of only the test sources' packages from ``debs``."""
    folder = tmp_path / "test-debs"
    folder.mkdir()
    for source in corpus_sources.TEST_SOURCES:
        for deb in debs.glob(f"{source.package}_*.deb"):
            shutil.copy(deb, folder)
    return folder


def tree_files(root: Path) -> dict[Path, bytes]:
    return {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def model_files(root: Path) -> dict[Path, bytes]:
    """Every file of every model folder (``<synset>/<model>/``), source.json included."""
    return {p.relative_to(root): p.read_bytes() for record in root.glob("*/*/source.json")
            for p in record.parent.rglob("*") if p.is_file()}


def test_test_only_build_is_the_full_builds_test_split(tmp_path, fixture_debs):
    debs, table = fixture_debs
    full, test = tmp_path / "full", tmp_path / "test"
    full_summary = corpus.build_corpus(full, debs, table, views=2, progress=False, log=quiet)
    only = only_test_debs(debs, tmp_path)
    assert [p.name for p in only.iterdir()] == ["sweethome3d-furniture_1.8-1_all.deb"]
    summary = corpus.build_corpus(test, only, table, views=2, test_only=True, progress=False,
                                  log=quiet)
    full_manifest = json.loads((full / "corpus.json").read_text())
    manifest = json.loads((test / "corpus.json").read_text())
    wanted = [m for m in full_manifest["models"] if m["split"] == "test"]
    # the same test models with the same records, in the same order (the dedup depends on it)
    assert manifest["models"] == summary.models == wanted and len(wanted) == 2
    assert (full_manifest["splits"], manifest["splits"]) == (list(corpus.SPLITS), ["test"])
    assert manifest["packages"] == full_manifest["packages"][:1]
    assert [p["package"] for p in manifest["packages"]] == ["sweethome3d-furniture"]
    # every file of every test model folder, byte for byte, and no other model folder
    test_models = {m["model"] for m in wanted}
    assert model_files(test) == {k: v for k, v in model_files(full).items()
                                 if k.parts[1] in test_models}
    assert (test / "splits" / "test_list.txt").read_bytes() == \
        (full / "splits" / "test_list.txt").read_bytes()
    assert sorted(p.name for p in (test / "splits").iterdir()) == ["test_list.txt"]
    # the test candidates left out, for the same reasons, in the same order; a copy of a test
    # model in the other test library is left out in both
    in_test = [e for e in full_summary.excluded
               if e["key"].split("/")[1] in corpus_sources.TEST_LIBRARIES]
    assert summary.excluded == in_test
    assert {e["key"]: e["reason"] for e in in_test} == {
        "sweethome3d-furniture/BlendSwap-CC-BY/arm2":
            "the same mesh file as sweethome3d-furniture/BlendSwap-CC-0/arm1",
        "sweethome3d-furniture/BlendSwap-CC-BY/plant2": "not one of the ViPC categories"}
    assert summary.line().startswith("2 models (2 test); 2 left out")


def test_test_only_refuses_a_full_build_and_a_full_build_completes_a_test_only_one(
        tmp_path, fixture_debs, monkeypatch):
    debs, table = fixture_debs
    shipped = corpus.read_mapping
    monkeypatch.setattr(corpus, "read_mapping", lambda path: shipped(table))  # for the CLI
    full = tmp_path / "full"
    corpus.build_corpus(full, debs, table, views=2, progress=False, log=quiet)
    before = tree_files(full)
    only = only_test_debs(debs, tmp_path)
    r = CliRunner().invoke(vipc, ["corpus", "--out", str(full), "--debs", str(only),
                                  "--test-only", "--views", "2", "--no-progress"])
    assert r.exit_code == 1
    assert r.output.startswith(f"Error: {full}: holds a full build (train/val models such as ")
    assert r.output.count("\n") == 1 and "would delete" in r.output
    assert tree_files(full) == before  # nothing touched
    grown = tmp_path / "grown"
    r = CliRunner().invoke(vipc, ["corpus", "--out", str(grown), "--debs", str(only),
                                  "--test-only", "--views", "2", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "2 models (2 test)" in r.output
    assert json.loads((grown / "corpus.json").read_text())["splits"] == ["test"]
    corpus.build_corpus(grown, debs, table, views=2, progress=False, log=quiet)
    assert tree_files(grown) == before  # exactly a full build


def test_rerun_skips_written_models_and_leaves_no_staging(tmp_path, fixture_debs):
    debs, table = fixture_debs
    out = tmp_path / "corpus"
    corpus.build_corpus(out, debs, table, progress=False, log=lambda m: None)
    obj = next(out.glob("03001627/*chair1/models/model_normalized.obj"))
    obj.write_text("# edited\n")
    record_file = obj.parent.parent / "source.json"
    record = json.loads(record_file.read_text())
    record_file.write_text(json.dumps({**record, "licence": "stale"}))
    lamp = "sweethome3d-furniture/Contributions/lamp1"
    lamp_dir = next(p.parent for p in out.glob("*/*/source.json") if lamp in p.read_text())
    table.write_text(table.read_text().replace(f"{lamp}\tlamp\t", f"{lamp}\texclude\tlamp?"))
    corpus.build_corpus(out, debs, table, progress=False, log=lambda m: None)
    assert obj.read_text() == "# edited\n"  # written models are kept, not redone
    assert json.loads(record_file.read_text()) == record  # but their records are refreshed
    assert not lamp_dir.exists()  # one the table now leaves out is removed
    assert not (out / ".work").exists()
    assert not list(out.glob(".extract-*"))


def test_ac3d_conversion_keeps_geometry_and_colour(tmp_path, fixture_debs):
    debs, table = fixture_debs
    out = tmp_path / "corpus"
    corpus.build_corpus(out, debs, table, progress=False, log=lambda m: None)
    glb = next(out.glob("02958343/*/models/model_normalized.glb"))
    mesh = trimesh.load(glb, force="mesh")
    quad = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]], float)
    # the same surface: its corners and its area (2 x 1)
    assert np.array_equal(np.unique(mesh.vertices.round(6), axis=0), np.unique(quad, axis=0))
    assert mesh.area == pytest.approx(2.0)
    assert tuple(mesh.visual.face_colors[0][:3]) == (255, 0, 0)


def test_ac_polygons_only_keeps_exactly_the_polygons():
    rng = np.random.default_rng(5)
    surfaces, expected = [], []
    for n in range(12):
        kind, refs = (0, 1, 2, 4)[int(rng.integers(0, 4))], int(rng.integers(2, 6))
        block = [f"SURF 0x{(kind | 0x10):02x}"] + (["mat 0"] if n % 2 else []) + \
            [f"refs {refs}"] + [f"{j} 0.5 0.5" for j in range(refs)]
        if kind in (0, 4) and refs >= 3:  # polygons and TORCS's triangle strips
            expected.append(block)
        if n % 3 == 0:
            block = block[:2] + ["  "] + block[2:]  # blank lines inside surfaces, as in real files
        surfaces.append(block)
    text = "AC3Db\nOBJECT poly\nnumvert 6\n" + "0 0 0\n" * 6 + f"numsurf {len(surfaces)}\n" + \
        "".join(line + "\n" for b in surfaces for line in b) + "kids 0\n"
    got = corpus_convert.ac_polygons_only(text)
    assert got == ("AC3Db\nOBJECT poly\nnumvert 6\n" + "0 0 0\n" * 6 + f"numsurf {len(expected)}\n"
                   + "".join(line + "\n" for b in expected for line in b) + "kids 0\n")
    with pytest.raises(ValueError, match="malformed AC3D surface list"):
        corpus_convert.ac_polygons_only("numsurf 2\nSURF 0x10\nrefs 3\n0 0 0\n")


def ac_textured(parts: int) -> str:
    """``parts`` quads on one texture, side by side, and one quad in a plain colour."""
    objects = []
    for k in range(parts + 1):
        texture = 'texture "skin.png"\n' if k < parts else ""
        objects.append(f'OBJECT poly\nname "p{k}"\n{texture}numvert 4\n'
                       + "".join(f"{x + 3 * k} {y} 0\n" for x, y in ((0, 0), (2, 0), (2, 1), (0, 1)))
                       + f"numsurf 1\nSURF 0x10\nmat {int(k == parts)}\nrefs 4\n"
                       "0 0 0\n1 1 0\n2 1 1\n3 0 1\nkids 0\n")
    return ("AC3Db\n"
            'MATERIAL "white" rgb 1 1 1  amb 0.2 0.2 0.2  emis 0 0 0  spec 0 0 0  shi 10  trans 0\n'
            'MATERIAL "blue" rgb 0 0 1  amb 0.2 0.2 0.2  emis 0 0 0  spec 0 0 0  shi 10  trans 0\n'
            f"OBJECT world\nkids {parts + 1}\n" + "".join(objects))


def test_ac3d_parts_on_one_texture_become_one_mesh_with_a_bounded_texture(tmp_path, monkeypatch):
    from PIL import Image

    root = tmp_path / "root"
    folder = root / "pkg" / "plane"
    folder.mkdir(parents=True)
    (folder / "plane.ac").write_text(ac_textured(5))
    Image.new("RGB", (64, 32), (200, 10, 10)).save(folder / "skin.png")
    monkeypatch.setattr(corpus_convert, "MAX_TEXTURE", 16)
    c = corpus_sources.Candidate(key="pkg/plane/plane", name="plane", package="pkg", library="plane",
                         model_id="plane", file="pkg/plane/plane.ac")
    dest = tmp_path / "dest"
    dest.mkdir()
    corpus_convert.write_ac_model(c, root, dest)
    scene = trimesh.load(dest / "model_normalized.glb", force="scene")
    meshes = list(scene.geometry.values())
    assert len(meshes) == 2  # the five textured parts merged, the blue one apart
    textured = [m for m in meshes if isinstance(m.visual, trimesh.visual.TextureVisuals)]
    assert len(textured) == 1 and len(textured[0].faces) == 10
    assert textured[0].visual.material.baseColorTexture.size == (16, 8)
    plain = [m for m in meshes if m not in textured][0]
    assert tuple(plain.visual.face_colors[0][:3]) == (0, 0, 255)
    assert sum(m.area for m in meshes) == pytest.approx(12.0)


def test_catalog_rotation_matches_matrix_product():
    R = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    rng = np.random.default_rng(3)
    v = rng.normal(size=(5, 3))
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "vt 0.5 0.5\nvn 1 0 0\nf 1 2 3\n"
    turned = corpus_convert._rotate_obj(text, tuple(R.ravel()))
    rows = [line.split() for line in turned.splitlines()]
    got = np.array([[float(x) for x in r[1:]] for r in rows if r[0] == "v"])
    assert np.allclose(got, v @ R.T, atol=1e-5)
    assert [r for r in rows if r[0] == "vn"] == [["vn", "0", "0", "-1"]]
    assert ["vt", "0.5", "0.5"] in rows and ["f", "1", "2", "3"] in rows


def test_category_table_errors_name_file_and_line(tmp_path):
    bad = tmp_path / "t.tsv"
    bad.write_text("key\tcategory\nsweethome3d-furniture/A/x\tchairs\n")
    with pytest.raises(corpus_sources.CorpusError, match=r"t.tsv:2: unknown category 'chairs'"):
        corpus.read_mapping(bad)
    bad.write_text("a/b/c\tchair\na/b/c\ttable\n")
    with pytest.raises(corpus_sources.CorpusError, match=r"t.tsv:2: a/b/c appears twice"):
        corpus.read_mapping(bad)


def test_shipped_table_is_valid_and_keeps_test_libraries_mapped():
    table = corpus.read_mapping()
    categories = {c for c, _ in table.values()}
    assert categories <= set(layout.SYNSETS) | {corpus.EXCLUDE}
    assert {"airplane", "car", "chair", "table", "watercraft"} <= categories
    assert any(k.split("/")[1] in corpus_sources.TEST_LIBRARIES for k in table)
    excluded = [k for k, (c, note) in table.items() if c == corpus.EXCLUDE]
    assert excluded and all(table[k][1] for k in excluded), "each exclusion says why"


def test_deb_reader_refuses_escapes_and_links(tmp_path):
    deb = write_deb(tmp_path, "evil", "1", {"usr/share/x/ok.txt": b"ok",
                                             "usr/share/x/../../../../outside.txt": b"no"},
                    links={"usr/share/x/link": "/etc/passwd"})
    dest = tmp_path / "dest"
    with pytest.raises(Exception):
        extract_data(deb, dest, ("usr/share/x/",))
    assert not (tmp_path / "outside.txt").exists()
    assert not (dest / "usr/share/x/link").exists()


def test_deb_reader_names_a_corrupt_file(tmp_path):
    bad = tmp_path / "broken_1_all.deb"
    bad.write_bytes(b"!<arch>\ndebian-binary   0\n")
    with pytest.raises(DebError, match="broken_1_all.deb: truncated or corrupt"):
        extract_data(bad, tmp_path / "d", ("usr/",))
    (tmp_path / "notdeb_1_all.deb").write_bytes(b"PK\x03\x04")
    with pytest.raises(DebError, match="notdeb_1_all.deb: not a .deb"):
        extract_data(tmp_path / "notdeb_1_all.deb", tmp_path / "d", ("usr/",))
    found = fetch_deb("broken", tmp_path)
    assert (found.version, found.sha256) == ("1", hashlib.sha256(bad.read_bytes()).hexdigest())


@pytest.mark.slow
def test_no_test_model_reaches_a_training_shard(tmp_path, fixture_debs):
    """The whole recipe of docs/CORPUS.md: corpus, generate, shard with the corpus's lists."""
    debs, table = fixture_debs
    out, tree, shards = tmp_path / "corpus", tmp_path / "tree", tmp_path / "shards"
    corpus.build_corpus(out, debs, table, views=2, progress=False, log=lambda m: None)
    r = CliRunner().invoke(vipc, ["generate", "--meshes", str(out), "--out", str(tree),
                                  "--views", "2", "--size", "48", "--points", "128",
                                  "--no-progress"])
    assert r.exit_code == 0, r.output
    lists = ",".join(f"{s}={out / 'splits' / f'{s}_list.txt'}" for s in corpus.SPLITS)
    r = CliRunner().invoke(vipc, ["shard", "--src", str(tree), "--out", str(shards),
                                  "--split-lists", lists, "--no-progress"])
    assert r.exit_code == 0, r.output
    test = {f"{k.synset}/{k.model}" for k in corpus.split_keys(out, "test")}
    seen = {}
    for split in ("train", "val", "test"):
        names = set()
        for tar in sorted(shards.glob(f"{split}-*.tar")):
            with tarfile.open(tar) as t:
                names |= {m.name for m in t.getmembers()}
        seen[split] = {t for t in test if any(t.replace("/", "_") in n or t in n for n in names)}
    assert seen["test"] == test and len(test) == 2
    assert seen["train"] == set() and seen["val"] == set()
