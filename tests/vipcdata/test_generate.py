import json
import os
import pickle
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from vipcdata import layout
from vipcdata.cli import main as vipc
from vipcdata.generation import procedural
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.generation.meshes import MeshError, find_meshes, load_object
from vipcdata.layout import split_objects

TINY = GenerateConfig(views=3, size=48, points=128)
TINY_ARGS = ["--views", "3", "--size", "48", "--points", "128", "--no-progress"]


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def read_tree_independently(root: Path):
    """A reader written from docs/FORMAT.md alone, the way the reference loaders read it."""
    line = re.compile(r"^(\d{8});([^;/]+);(\d{2})$")
    items = []
    for name in ("train_list.txt", "test_list.txt"):
        for text in (root / name).read_text().splitlines():
            m = line.match(text)
            assert m, text
            items.append(m.groups())
    for syn, model, vv in items:
        partial = pickle.load(open(root / "ShapeNetViPC-Partial" / syn / model / f"{vv}.dat", "rb"))
        gt = pickle.load(open(root / "ShapeNetViPC-GT" / syn / model / f"{vv}.dat", "rb"))
        assert partial.dtype == np.float32 and partial.ndim == 2 and partial.shape[1] == 3
        assert gt.dtype == np.float32 and gt.ndim == 2 and gt.shape[1] == 3
        # Unit sphere, up to float32 rounding.
        assert np.linalg.norm(gt, axis=1).max() <= 1 + 1e-5
        rendering = root / "ShapeNetViPC-View" / syn / model / "rendering"
        img = cv2.imread(str(rendering / f"{vv}.png"), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape[2] == 4
        meta = (rendering / "rendering_metadata.txt").read_text().splitlines()
        assert all(len(x.split()) == 5 for x in meta)
        names = (rendering / "renderings.txt").read_text().split()
        assert f"{vv}.png" in names and len(names) == len(meta)
    return items


def test_tree_reads_back_with_an_independent_reader(small_tree):
    items = read_tree_independently(small_tree)
    objects = {(s, m) for s, m, _ in items}
    assert len(objects) == 6 and len(items) == 6 * 4
    train = {tuple(x.split(";")[:2]) for x in (small_tree / "train_list.txt").read_text().split()}
    test = {tuple(x.split(";")[:2]) for x in (small_tree / "test_list.txt").read_text().split()}
    assert train and test and not train & test  # split by object
    assert len(layout.read_list(small_tree / "train_list.txt")) == 4 * len(train)


def test_same_output_whatever_the_worker_count(tmp_path):
    tasks = procedural_tasks([("table", 2), ("sofa", 2), ("car", 1)], seed=7)
    cfg = GenerateConfig(views=3, size=48, points=128, seed=7)
    generate(tasks, tmp_path / "one", cfg, workers=1, progress=False, log=lambda m: None)
    generate(list(reversed(tasks)), tmp_path / "two", cfg, workers=2, progress=False,
             log=lambda m: None)
    a, b = tree_bytes(tmp_path / "one"), tree_bytes(tmp_path / "two")
    assert len(a) > 5 * 3 * 5 and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def test_resume_after_a_kill_gives_the_uninterrupted_tree(tmp_path):
    spec = "chair:10"
    cmd = [sys.executable, "-m", "vipcdata.cli", "generate", "--procedural", spec,
           "--out", str(tmp_path / "killed"), *TINY_ARGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    view_root = tmp_path / "killed" / "ShapeNetViPC-View" / "03001627"
    deadline = time.time() + 120
    while time.time() < deadline:
        if view_root.is_dir() and len(list(view_root.iterdir())) >= 2:
            break
        time.sleep(0.02)
    proc.kill()
    proc.wait()
    done_before = len(list(view_root.iterdir()))
    assert 2 <= done_before < 10, "the run finished before it could be killed"
    result = CliRunner().invoke(vipc, ["generate", "--procedural", spec, "--out",
                                       str(tmp_path / "killed"), *TINY_ARGS])
    assert result.exit_code == 0, result.output
    assert f"skipped {done_before}" in result.output
    CliRunner().invoke(vipc, ["generate", "--procedural", spec, "--out",
                              str(tmp_path / "clean"), *TINY_ARGS])
    a, b = tree_bytes(tmp_path / "killed"), tree_bytes(tmp_path / "clean")
    assert not (tmp_path / "killed" / ".work").exists() or \
        not any((tmp_path / "killed" / ".work").iterdir())
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []


def _write_bad_meshes(folder: Path):
    folder.mkdir(parents=True)
    good = trimesh.creation.box((1, 2, 0.5))
    good.export(folder / "good.obj")
    (folder / "garbage.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n"
                                         b"\x00\x01")
    (folder / "empty.obj").write_text("")
    (folder / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    (folder / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (folder / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n")
    huge = trimesh.creation.box((1, 1, 1))
    huge.vertices *= 1e9
    huge.export(folder / "huge.stl")
    (folder / "binary.obj").write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    ply = good.export(file_type="ply")
    (folder / "misnamed.obj").write_bytes(ply)  # a PLY file under .obj
    (folder / "cutply.ply").write_bytes(ply[:-40])  # header complete, data short
    stl = good.export(file_type="stl")
    (folder / "cutstl.stl").write_bytes(stl[:-30])
    return {"garbage": "PLY file: its header never ends", "empty": "empty file (0 bytes)",
            "nan": "NaN or infinite", "nofaces": "no faces", "flat": "zero surface area", "huge": "absurd size",
            "binary": "not a valid OBJ file: binary data", "misnamed": "a PLY file named .obj",
            "cutply": "truncated or corrupt PLY data", "cutstl": "truncated STL file: 654 bytes, its header "
            "announces 12 triangles (684 bytes)"}


def test_each_kind_of_bad_mesh_is_reported_and_the_run_goes_on(tmp_path):
    expected = _write_bad_meshes(tmp_path / "in")
    out = tmp_path / "out"
    result = CliRunner().invoke(vipc, ["generate", "--meshes", str(tmp_path / "in"),
                                       "--category", "cabinet", "--out", str(out), *TINY_ARGS])
    assert result.exit_code == 0, result.output
    records = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    by_model = {r["model"]: r for r in records}
    assert set(by_model) == set(expected)
    for model, reason in expected.items():
        assert reason in by_model[model]["reason"], by_model[model]
        assert f"{model}." in by_model[model]["reason"]  # names the file
        # One line per failure on the console, naming the file.
        assert any(f"{model}." in ln and reason in ln for ln in result.output.splitlines())
    assert layout.complete_objects(out) == [layout.ObjectKey("02933112", "good")]
    assert "done 1" in result.output and f"failed {len(expected)}" in result.output
    # Nothing half-written for the failed ones.
    for tree in layout.TREES:
        assert sorted(p.name for p in (out / tree / "02933112").iterdir()) == ["good"]


def test_permission_denied_is_said(tmp_path, monkeypatch):
    """An unreadable file (tests may run as root, who reads anything: the denial is simulated)."""
    import builtins

    path = tmp_path / "locked.obj"
    trimesh.creation.box((1, 1, 1)).export(path)
    real_open = builtins.open

    def guarded(file, *args, **kwargs):
        if Path(file) == path:
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded)
    with pytest.raises(MeshError, match=r"locked\.obj: permission denied"):
        load_object(path)


def test_exit_status_when_nothing_succeeds(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "bad.obj").write_text("v 0 0 0\n")
    result = CliRunner().invoke(vipc, ["generate", "--meshes", str(tmp_path / "in"),
                                       "--category", "lamp", "--out", str(tmp_path / "o"),
                                       *TINY_ARGS])
    assert result.exit_code == 1
    for args in (["--procedural", "chair:1", "--meshes", "x"], ["--procedural", "spoon:3"],
                 ["--procedural", "chair:1", "--elevation", "30"],
                 ["--meshes", str(tmp_path / "missing")]):
        result = CliRunner().invoke(vipc, ["generate", "--out", str(tmp_path / "o2"), *args])
        assert result.exit_code == 2, args
        assert "Error" in result.output


def _textured_two_part_obj(folder: Path):
    folder.mkdir(parents=True, exist_ok=True)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:, :4] = (255, 0, 0)
    tex[:, 4:] = (0, 0, 255)
    cv2.imwrite(str(folder / "tex.png"), tex)
    (folder / "model.mtl").write_text("newmtl wood\nKd 1 1 1\nmap_Kd tex.png\n"
                                      "newmtl metal\nKd 0.2 0.8 0.2\n")
    (folder / "model.obj").write_text(
        "mtllib model.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "usemtl wood\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
        "v 0 0 1\nv 1 0 1\nv 1 1 1\nusemtl metal\nf 5 6 7\n")


def test_mesh_inputs_v1_v2_folder_glob_and_list(tmp_path):
    v1 = tmp_path / "v1" / "03001627" / "abc"
    _textured_two_part_obj(v1)
    (v1 / "model.obj").rename(v1 / "model.obj")
    v2 = tmp_path / "v2" / "04379243" / "def" / "models"
    _textured_two_part_obj(v2)
    (v2 / "model.obj").rename(v2 / "model_normalized.obj")
    s1 = find_meshes(str(tmp_path / "v1"))
    assert [(s.synset, s.model) for s in s1] == [("03001627", "abc")]
    s2 = find_meshes(str(tmp_path / "v2"))
    assert [(s.synset, s.model) for s in s2] == [("04379243", "def")]
    loose = tmp_path / "loose"
    loose.mkdir()
    trimesh.creation.box().export(loose / "a.stl")
    trimesh.creation.icosphere().export(loose / "b.ply")
    trimesh.creation.cylinder(0.5, 1).export(loose / "c.off")
    found = find_meshes(str(loose), category="sofa")
    assert [(s.synset, s.model) for s in found] == [("04256520", m) for m in "abc"]
    assert len(find_meshes(str(loose / "*.st*"), category="sofa")) == 1
    listing = tmp_path / "list.txt"
    listing.write_text("loose/a.stl\n# a comment\n" + str(loose / "b.ply"))
    assert [s.model for s in find_meshes(str(listing), category="sofa")] == ["a", "b"]
    with pytest.raises(MeshError, match="--category"):
        find_meshes(str(loose))


def test_multi_part_textured_obj_and_scene_transforms_are_merged(tmp_path):
    _textured_two_part_obj(tmp_path / "m")
    obj = load_object(tmp_path / "m" / "model.obj")
    assert len(obj.faces) == 3 and len(obj.parts) == 2
    # Both parts survive, textures included, and are normalised together.
    assert np.linalg.norm(obj.vertices, axis=1).max() == pytest.approx(1.0)
    visuals = {type(p.visual).__name__ for p in obj.parts}
    assert "TextureVisuals" in visuals
    # A scene with node transforms: the boxes end up where the transforms put them.
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((1, 1, 1)), transform=trimesh.transformations
                       .translation_matrix([10, 0, 0]))
    scene.add_geometry(trimesh.creation.box((1, 1, 1)), transform=trimesh.transformations
                       .translation_matrix([-10, 0, 0]))
    scene.export(tmp_path / "scene.glb")
    obj = load_object(tmp_path / "scene.glb")
    assert obj.scale == pytest.approx(np.linalg.norm([10.5, 0.5, 0.5]))
    assert np.allclose(obj.center, 0, atol=1e-9)
    # And the whole thing renders, textured part in colour.
    out = tmp_path / "out"
    result = CliRunner().invoke(vipc, ["generate", "--meshes", str(tmp_path / "m" / "model.obj"),
                                       "--category", "chair", "--out", str(out), "--views", "2",
                                       "--size", "64", "--points", "64", "--no-progress"])
    assert result.exit_code == 0, result.output
    img = cv2.imread(str(layout.image_path(out, layout.ObjectKey("03001627", "model"), 0)),
                     cv2.IMREAD_UNCHANGED)
    colored = img[img[..., 3] > 200][:, :3].astype(int)
    assert len(colored) > 50
    spread = colored.max(0) - colored.min(0)
    assert spread.max() > 60  # not one flat colour: texture and materials reach the image


def test_procedural_families_vary_and_are_seeded():
    for cat in procedural.GENERATORS:
        extents = []
        for i in range(6):
            rng = np.random.default_rng(i)
            mesh = procedural.build(cat, rng)[0]
            assert mesh.is_watertight, cat
            extents.append(mesh.extents / np.linalg.norm(mesh.extents))
        extents = np.array(extents)
        assert extents.std(axis=0).max() > 0.02, cat  # proportions change
        a = procedural.build(cat, np.random.default_rng(3))[0]
        b = procedural.build(cat, np.random.default_rng(3))[0]
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert procedural.parse_spec("airplane:2, chair:3") == [("airplane", 2), ("chair", 3)]
    assert len(procedural.parse_spec("all:1")) == 8
    with pytest.raises(ValueError, match="unknown category"):
        procedural.parse_spec("spoon:1")


def test_split_is_by_object_seeded_and_stratified():
    keys = [layout.ObjectKey(s, f"m{i}") for s in ("a", "b") for i in range(10)]
    train, test = split_objects(keys, 0.8, seed=0)
    assert len(train) == 16 and len(test) == 4
    assert {k.synset for k in test} == {"a", "b"}
    assert split_objects(keys, 0.8, seed=0) == (train, test)
    assert split_objects(keys, 0.8, seed=1) != (train, test)


def test_categories_first_orders_round_robin():
    keys = [layout.ObjectKey(s, m) for s, m in (("b", "1"), ("a", "2"), ("a", "1"), ("a", "3"), ("c", "1"))]
    assert [(k.synset, k.model) for k in layout.categories_first(keys)] == \
        [("a", "1"), ("b", "1"), ("c", "1"), ("a", "2"), ("a", "3")]
    assert layout.categories_first([]) == []


def test_cli_end_to_end_with_preview(tmp_path, monkeypatch):
    import vipcdata.storage.preview

    shown = []
    real_sheet = vipcdata.storage.preview.dataset_sheet
    monkeypatch.setattr(vipcdata.storage.preview, "dataset_sheet",
                        lambda root, keys, views: shown.append(list(keys)) or real_sheet(root, keys, views))
    out = tmp_path / "data"
    result = CliRunner().invoke(vipc, ["generate", "--procedural", "airplane:2,watercraft:2",
                                       "--out", str(out), "--workers", "2", "--save-meshes",
                                       "--preview", "2", *TINY_ARGS])
    assert result.exit_code == 0, result.output
    assert "done 4" in result.output
    assert {k.synset for k in shown[0]} == {"02691156", "04530566"}  # one per category, not two airplanes
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[0] > 400 and sheet.std() > 10
    meshes = sorted((out / "meshes").rglob("*.ply"))
    assert len(meshes) == 4 and len(trimesh.load(meshes[0]).faces) > 10
    key = layout.complete_objects(out)[0]
    one = out / "ShapeNetViPC-Partial" / key.synset / key.model
    result = CliRunner().invoke(vipc, ["preview", str(one), "--views", "2"])
    assert result.exit_code == 0, result.output
    assert (out / "previews" / f"{key.synset}_{key.model}.png").is_file()
    cams = json.loads((key.dir(out, layout.VIEW_DIR) / "cameras.json").read_text())
    assert cams["schema_version"] == 1 and len(cams["views"]) == 3
    assert all(25 <= v["elevation"] < 30 and 0.65 <= v["distance_ratio"] < 0.95
               for v in cams["views"])


def test_black_background_and_depth_partials(tmp_path):
    cfg = GenerateConfig(views=2, size=48, points=64, background="black",
                         partial_method="depth")
    generate(procedural_tasks([("lamp", 1)], 0), tmp_path, cfg, progress=False,
             log=lambda m: None)
    key = layout.complete_objects(tmp_path)[0]
    img = cv2.imread(str(layout.image_path(tmp_path, key, 0)), cv2.IMREAD_UNCHANGED)
    assert img.ndim == 3 and img.shape[2] == 3
    sil = cv2.imread(str(key.dir(tmp_path, layout.VIEW_DIR) / "silhouette" / "00.png"), -1) > 0
    grown = cv2.dilate(sil.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    # Black beyond the anti-aliased outline, shaded colour inside.
    assert img[~grown].max() == 0 and img[sil].mean() > 40
    assert layout.read_dat(layout.partial_path(tmp_path, key, 1)).shape == (64, 3)


def test_malicious_dat_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "00.dat"
    path.write_bytes(pickle.dumps(Evil(), protocol=2))
    with pytest.raises(layout.UnsafePickleError, match="00.dat"):
        layout.read_dat(path)
    assert not marker.exists()
    path.write_bytes(layout.dat_bytes(np.ones((5, 3)))[:-7])
    with pytest.raises(ValueError, match="unreadable"):
        layout.read_dat(path)
