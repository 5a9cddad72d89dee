"""Classes of real meshes that `vipc generate --meshes` met on the open corpus (docs/CORPUS.md),
each rebuilt here in miniature: the mesh is generated, not refused."""

import cv2
import numpy as np
import trimesh
from click.testing import CliRunner

from vipcdata import layout
from vipcdata.cli import main as vipc
from vipcdata.generation.meshes import load_parts


def _generate(mesh, out):
    result = CliRunner().invoke(vipc, ["generate", "--meshes", str(mesh), "--category", "chair",
                                       "--out", str(out), "--views", "2", "--size", "64",
                                       "--points", "64", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert not (out / "failures.jsonl").is_file() or not (out / "failures.jsonl").read_text()
    return cv2.imread(str(layout.image_path(out, layout.ObjectKey("03001627", mesh.stem), 0)),
                      cv2.IMREAD_UNCHANGED)


def test_texture_without_texture_coordinates_renders_in_its_mean_colour(tmp_path):
    """An MTL names a texture (map_Kd) for a part whose OBJ has no vt lines: the renderer's
    shader failed to compile ('uv_0 undeclared') and the object was refused."""
    folder = tmp_path / "m"
    folder.mkdir()
    texture = np.zeros((8, 8, 3), np.uint8)
    texture[..., 2] = 200  # BGR: red 200, the mean the part must take
    texture[:4, :, 1] = 100  # green 100 on half: mean 50
    cv2.imwrite(str(folder / "wood.png"), texture)
    (folder / "model.mtl").write_text("newmtl wood\nKd 1 1 1\nmap_Kd wood.png\n")
    box = trimesh.creation.box((1, 1, 1))
    lines = ["mtllib model.mtl", "usemtl wood"] + [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    (folder / "model.obj").write_text("\n".join(lines) + "\n")
    (part,) = load_parts(folder / "model.obj")
    assert isinstance(part.visual, trimesh.visual.ColorVisuals)
    assert tuple(part.visual.face_colors[0]) == (200, 50, 0, 255)
    img = _generate(folder / "model.obj", tmp_path / "out")
    lit = img[img[..., 3] > 200][:, 2::-1].astype(int)  # RGB of the object's pixels
    assert len(lit) > 50
    assert (lit[:, 0] > lit[:, 1]).all() and (lit[:, 1] >= lit[:, 2]).all()  # its hue, shaded


def test_huge_textures_are_shrunk_once_for_the_renderer(tmp_path):
    """Aircraft with a hundred parts on one 4096-pixel atlas: the renderer uploaded the atlas per
    part (gigabytes, minutes per object). Textures reach it at most MAX_TEXTURE wide."""
    from PIL import Image

    from vipcdata.generation.meshes import MAX_TEXTURE, _fit_textures

    atlas = Image.new("RGB", (4 * MAX_TEXTURE, 2 * MAX_TEXTURE), (10, 200, 10))
    parts = []
    for k in range(3):
        box = trimesh.creation.box((1, 1, 1))
        box.apply_translation([2 * k, 0, 0])
        box.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(k).random((8, 2)),
                                                   image=atlas)
        parts.append(box)
    parts[2].visual.material.image = atlas.copy()  # a second image of the same size
    _fit_textures(parts)
    images = [p.visual.material.image for p in parts]
    assert all(im.size == (MAX_TEXTURE, MAX_TEXTURE // 2) for im in images)
    assert images[0] is images[1] and images[2] is not images[0]  # shared stays shared
    assert np.asarray(images[0])[0, 0].tolist() == [10, 200, 10]
