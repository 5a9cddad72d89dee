"""`xmfnet complete --depth --rgb --intrinsics`: a synthetic RGB-D capture made by our own
renderer with a sensor preset goes back to the object's surface, through the model and back
into the camera frame."""

import json

import cv2
import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from vipcdata import layout
from vipcdata.cameras import GL_TO_CV
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.images import decode_depth
from vipcdata.sensors import PRESETS
from xmfnet.capture import from_model_frame, read_capture, to_model_frame
from xmfnet.checkpoints import save_model_file
from xmfnet.cli import main as xmfnet_cli
from xmfnet.config import get_config
from xmfnet.nn import XMFnet


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """One rendered view as a depth camera would give it: 16-bit millimetre-style depth
    (1000 per object unit) with the kinect-like sensor's errors, the colour render, a mask and
    K.json; plus the GT in the camera frame."""
    root = tmp_path_factory.mktemp("capture")
    tree = root / "tree"
    generate(procedural_tasks([("chair", 1)], 0), tree,
             GenerateConfig(views=2, size=128, points=1024, complete_points=8192),
             progress=False, log=lambda m: None)
    key = layout.complete_objects(tree)[0]
    vdir = key.dir(tree, layout.VIEW_DIR)
    rec = json.loads((vdir / "cameras.json").read_text())["views"][1]
    code = cv2.imread(str(vdir / "depth" / "01.png"), cv2.IMREAD_UNCHANGED)
    depth = decode_depth(code, rec["depth_near"], rec["depth_far"])
    # What a Kinect-like camera would give of it: noisy, quantised, holes at edges, a depth
    # image again (each measurement at its nearest pixel).
    K = np.array(rec["K"])
    pts = PRESETS["kinect-like"].apply(depth, K, np.random.default_rng(0))
    u = np.round(pts[:, 0] / pts[:, 2] * K[0, 0] + K[0, 2]).astype(int)
    v = np.round(pts[:, 1] / pts[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    sensed = np.zeros_like(depth)
    sensed[v[inside], u[inside]] = pts[inside, 2]
    cv2.imwrite(str(root / "depth.png"), np.round(sensed * 1000).astype(np.uint16))
    (root / "K.json").write_text(json.dumps({"K": rec["K"]}))
    gt = layout.read_dat(layout.gt_path(tree, key, 1)) @ GL_TO_CV.T + [0, 0, rec["distance"]]
    return {"depth": root / "depth.png", "rgb": vdir / "rendering" / "01.png",
            "mask": vdir / "silhouette" / "01.png", "K": root / "K.json", "gt": gt,
            "root": root}


def nearest(a, b):
    return torch.cdist(torch.as_tensor(a)[None], torch.as_tensor(b)[None])[0].min(1).values.numpy()


def test_capture_back_projects_onto_the_object(capture):
    cap = read_capture(capture["depth"], capture["rgb"], capture["K"], capture["mask"], 1000.0)
    d = nearest(cap.points, capture["gt"])
    assert len(cap.points) > 300 and d.mean() < 0.02 and np.quantile(d, 0.95) < 0.04
    # Controls: an axis flipped (the GL/OpenCV confusion) or a 10% depth-scale error put the
    # points well off the surface.
    for wrong in (cap.points * [1, -1, 1], cap.points * 1.1):
        assert nearest(wrong, capture["gt"]).mean() > 3 * d.mean()
    outside = ~cap.mask
    assert (cap.image[outside] == 0).all() and cap.image[cap.mask].any()
    normalised, center, scale = to_model_frame(cap.points)
    assert np.linalg.norm(normalised, axis=1).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(from_model_frame(normalised, center, scale), cap.points,
                               atol=1e-6)


def test_cli_completes_a_capture_in_its_camera_frame(capture, tmp_path):
    """An untrained small network: its output ends with FPS(partial) (keep_points), which must
    come back onto the captured surface; the rest is the decoder's."""
    cfg = get_config("small")
    torch.manual_seed(0)
    save_model_file(tmp_path / "m.pt", cfg, XMFnet(cfg).state_dict())
    out = tmp_path / "done.ply"
    res = CliRunner().invoke(xmfnet_cli, [
        "complete", "--checkpoint", str(tmp_path / "m.pt"), "--depth", str(capture["depth"]),
        "--rgb", str(capture["rgb"]), "--intrinsics", str(capture["K"]),
        "--mask", str(capture["mask"]), "--out", str(out)])
    assert res.exit_code == 0, res.output
    done = np.asarray(trimesh.load(out).vertices)
    assert done.shape == (cfg.output_points, 3) and out.with_suffix(".png").is_file()
    cap = read_capture(capture["depth"], capture["rgb"], capture["K"], capture["mask"], 1000.0)
    kept = done[-cfg.keep_points:]
    assert nearest(kept, cap.points).max() < 1e-4  # copies of captured points, exactly back
    assert nearest(kept, capture["gt"]).mean() < 0.02  # ... on the object's surface


def test_capture_errors_name_the_file(capture, tmp_path):
    def run(*args):
        return CliRunner().invoke(xmfnet_cli, ["complete", "--checkpoint", str(tmp_path / "m.pt"),
                                               "--out", str(tmp_path / "o.ply"), *args])

    cfg = get_config("small")
    save_model_file(tmp_path / "m.pt", cfg, XMFnet(cfg).state_dict())
    base = ["--depth", str(capture["depth"]), "--rgb", str(capture["rgb"])]
    bad_k = tmp_path / "bad.json"
    bad_k.write_text('{"f": 3}')
    res = run(*base, "--intrinsics", str(bad_k))
    assert res.exit_code == 2 and "bad.json: not an intrinsics file" in res.output
    small_mask = tmp_path / "mask.png"
    cv2.imwrite(str(small_mask), np.full((10, 10), 255, np.uint8))
    res = run(*base, "--intrinsics", str(capture["K"]), "--mask", str(small_mask))
    assert res.exit_code == 2 and "mask.png: mask is (10, 10) pixels" in res.output
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((128, 128), np.uint8))
    res = run(*base, "--intrinsics", str(capture["K"]), "--mask", str(empty))
    assert res.exit_code == 2 and "only 0 measured pixels" in res.output
    res = run(*base)
    assert res.exit_code == 2 and "--depth needs --intrinsics" in res.output
    res = run("--depth", str(capture["depth"]), "--intrinsics", str(capture["K"]))
    assert res.exit_code == 2 and "pass --rgb" in res.output
