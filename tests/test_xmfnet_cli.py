"""`xmfnet train / eval / complete` end to end on tiny generated shards."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.storage.shards import ShardConfig, shard_tree
from xmfnet.clouds import read_pcd
from xmfnet.cli import main as xmf


@pytest.fixture(scope="module")
def shards(cli_tree, tmp_path_factory):
    root = tmp_path_factory.mktemp("xmf_cli")
    (root / "data").symlink_to(cli_tree, target_is_directory=True)  # tests read root / "data"
    shard_tree(cli_tree, root / "shards", ShardConfig(image_size=0), workers=1, progress=False,
               log=lambda m: None)
    return root


def _train(shards, out, *extra):
    args = ["train", "--shards", str(shards / "shards"), "--out", str(out), "--preset", "small",
            "--epochs", "2", "--batch-size", "4", "--workers", "0", "--no-progress", *extra]
    result = CliRunner().invoke(xmf, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result


def _steps(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()
            if json.loads(x)["kind"] == "step"]


def test_train_checkpoints_and_resumes_where_it_stopped(shards, tmp_path):
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "3")
    assert (run / "checkpoints" / "last.pt").is_file()
    assert [r["step"] for r in _steps(run)] == [1, 2, 3]
    result = _train(shards, run, "--max-steps", "5")
    assert "resumed" in result.output and "step 3" in result.output
    assert [r["step"] for r in _steps(run)] == [1, 2, 3, 4, 5]
    ckpt = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["step"] == 5


def test_weakly_supervised_training_runs(shards, tmp_path):
    run = tmp_path / "weak"
    _train(shards, run, "--mode", "weak", "--max-steps", "2")
    phases = [r["phase"] for r in _steps(run)]
    assert len(phases) == 2 and len(set(phases)) == 2  # the two alternating steps


def test_eval_is_deterministic_and_filters_categories(shards, tmp_path):
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "2")
    ckpt = str(run / "checkpoints" / "last.pt")
    outs = []
    for name in ("a", "b"):
        result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                          str(shards / "shards"), "--split", "train",
                                          "--workers", "0", "--out", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        assert "CD x1e3" in result.output and "F-score" in result.output
        outs.append(json.loads((tmp_path / name / "metrics.json").read_text()))
    assert outs[0] == outs[1] and outs[0]["refine"] is None
    refined = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards", str(shards / "shards"),
                                       "--split", "train", "--workers", "0", "--refine", "0.05",
                                       "--out", str(tmp_path / "r")])
    assert refined.exit_code == 0, refined.output
    assert "refined (post-processing, not the network)" in refined.output
    summary = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert summary["refine"] == {"snap": 0.05, "method": "plane", "neighbours": 8}
    assert summary["baseline"] == outs[0]["baseline"] and summary["mean"] != outs[0]["mean"]
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                      str(shards / "shards"), "--split", "train", "--workers",
                                      "0", "--categories", "chair", "--out", str(tmp_path / "c")])
    assert result.exit_code == 0, result.output
    text = (tmp_path / "c" / "metrics.md").read_text()
    assert "chair" in text and "airplane" not in text


def _write_pcd(path, pts, binary):
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n")
    if binary:
        path.write_bytes((head + "DATA binary\n").encode() + pts.astype("<f4").tobytes())
    else:
        rows = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in pts)
        path.write_text(head + "DATA ascii\n" + rows + "\n")


def test_pcd_reader_ascii_and_binary(tmp_path):
    pts = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    for binary in (False, True):
        path = tmp_path / f"p{binary}.pcd"
        _write_pcd(path, pts, binary)
        np.testing.assert_allclose(read_pcd(path), pts, atol=1e-5)


def test_complete_from_npy_ply_and_pcd(shards, tmp_path):
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "1")
    ckpt = str(run / "checkpoints" / "last.pt")
    view_dir = next((shards / "data" / "ShapeNetViPC-View" / "03001627").iterdir())
    model = view_dir.name
    partials = np.load(shards / "data" / "ShapeNetViPC-Partial" / "03001627" / model /
                       "partials.npy")
    inputs = {"p.npy": None, "p.ply": None, "p.pcd": None}
    np.save(tmp_path / "p.npy", partials[1])
    trimesh.PointCloud(partials[1]).export(tmp_path / "p.ply")
    _write_pcd(tmp_path / "p.pcd", partials[1], binary=True)
    outputs = []
    for name in inputs:
        out = tmp_path / f"{name}.done.ply"
        result = CliRunner().invoke(xmf, [
            "complete", "--checkpoint", ckpt, "--partial", str(tmp_path / name),
            "--image", str(view_dir / "rendering" / "01.png"),
            "--camera", str(view_dir / "cameras.json"), "--view", "1", "--out", str(out)])
        assert result.exit_code == 0, result.output
        done = np.asarray(trimesh.load(out).vertices)
        assert done.shape == (512, 3)  # the small preset's output size
        assert out.with_suffix(".png").is_file()
        outputs.append(done)
    # Same cloud in three formats, same completion; and it sits where the input was.
    np.testing.assert_allclose(outputs[0], outputs[1], atol=1e-4)
    np.testing.assert_allclose(outputs[0], outputs[2], atol=1e-4)
    assert np.linalg.norm(outputs[0].mean(0) - partials[1].mean(0)) < 0.5
    # --refine with a snap past the whole cloud and the nearest point: every output point is one
    # of the partial's, in the input's frame.
    out = tmp_path / "snapped.ply"
    result = CliRunner().invoke(xmf, [
        "complete", "--checkpoint", ckpt, "--partial", str(tmp_path / "p.npy"),
        "--image", str(view_dir / "rendering" / "01.png"), "--camera", str(view_dir / "cameras.json"),
        "--view", "1", "--refine", "10", "--refine-method", "nearest", "--out", str(out)])
    assert result.exit_code == 0, result.output
    snapped = np.asarray(trimesh.load(out).vertices)
    assert snapped.shape == (512, 3)
    gaps = np.linalg.norm(snapped[:, None] - partials[1][None], axis=-1).min(1)
    assert gaps.max() < 1e-4


def test_complete_draws_added_points_and_the_gt_beside(shards, tmp_path):
    import cv2

    from vipcdata.drawing import TRUTH
    from xmfnet.capture import into_model_frame, to_model_frame

    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "1")
    view_dir = next((shards / "data" / "ShapeNetViPC-View" / "03001627").iterdir())
    obj = Path("03001627") / view_dir.name
    partial = np.load(shards / "data" / "ShapeNetViPC-Partial" / obj / "partials.npy")[1]
    np.save(tmp_path / "p.npy", partial)
    np.save(tmp_path / "gt.npy", partial * [1, -1, 1])  # any cloud in the partial's frame
    out = tmp_path / "done.ply"
    result = CliRunner().invoke(xmf, [
        "complete", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--partial",
        str(tmp_path / "p.npy"), "--image", str(view_dir / "rendering" / "01.png"),
        "--camera", str(view_dir / "cameras.json"), "--view", "1", "--gt", str(tmp_path / "gt.npy"),
        "--out", str(out)])
    assert result.exit_code == 0, result.output
    png = cv2.imread(str(out.with_suffix(".png")))[..., ::-1]
    h, w = png.shape[:2]
    assert w == 3 * (h // 3)  # three views of partial, completion and GT
    gt_panel = png[:, 2 * w // 3:].reshape(-1, 3).astype(float)
    gt_panel = gt_panel[gt_panel.max(-1) > 60]
    ratio = gt_panel / gt_panel.max(-1, keepdims=True)
    assert (np.abs(ratio - np.divide(TRUTH, max(TRUTH))).max(-1) < 0.08).any()
    # the GT goes into the frame the partial was normalised in
    rotation = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    normalised, center, scale = to_model_frame(partial, rotation)
    assert np.allclose(into_model_frame(partial, center, scale, rotation), normalised, atol=1e-6)


def test_bad_inputs_get_one_clear_error(shards, tmp_path):
    bad = tmp_path / "nan.npy"
    np.save(bad, np.array([[0, 0, np.nan]] * 4, np.float32))
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "1")
    result = CliRunner().invoke(xmf, ["complete", "--checkpoint",
                                      str(run / "checkpoints" / "last.pt"), "--partial", str(bad),
                                      "--out", str(tmp_path / "o.ply")])
    assert result.exit_code == 2 and "nan.npy" in result.output and "NaN" in result.output
    junk = tmp_path / "scan.ply"
    junk.write_bytes(b"\x00\x01garbage" * 50)
    result = CliRunner().invoke(xmf, ["complete", "--checkpoint", str(run / "checkpoints" / "last.pt"),
                                      "--partial", str(junk), "--out", str(tmp_path / "o.ply")])
    assert result.exit_code == 2 and "scan.ply: not a valid PLY file" in result.output
    for args in (["train", "--shards", str(tmp_path / "none.json"), "--out", str(tmp_path / "x")],
                 ["train", "--shards", str(shards / "shards"), "--out", str(tmp_path / "x"),
                  "--mode", "semi"],
                 ["train", "--shards", str(shards / "shards"), "--out", str(tmp_path / "x"),
                  "--milestones", "a,b"],
                 ["train", "--shards", str(shards / "shards"), "--out", str(tmp_path / "x"),
                  "--categories", "spoon"]):
        result = CliRunner().invoke(xmf, args)
        assert result.exit_code == 2, (args, result.output)
        assert "Error" in result.output


def test_train_under_torchrun_two_processes(shards, tmp_path):
    """DDP on gloo through the CLI: both ranks step together; rank 0 alone writes."""
    import os
    import subprocess
    import sys

    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           "--master_port=29533", "-m", "xmfnet.cli", "train", "--shards",
           str(shards / "shards"), "--out", str(run), "--preset", "small", "--epochs", "1",
           "--batch-size", "2", "--workers", "2", "--val-shards", str(shards / "shards"), "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [r["step"] for r in _steps(run)] == [1, 2, 3]  # 12 pairs / (2 ranks x batch 2)
    assert proc.stderr.count("done: epoch") == 1
    # Validation covers the whole split (each pair once, both ranks' shares): the same table
    # a single process computes for the checkpoint.
    val = next(json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()
               if json.loads(x)["kind"] == "epoch")
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--shards",
                                      str(shards / "shards"), "--workers", "0", "--out", str(tmp_path / "ev")])
    assert result.exit_code == 0, result.output
    single = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert val["val_pairs"] == single["overall"]["n"] == 6  # 2 test objects x 3 views
    assert val["val_cd"] == pytest.approx(single["mean"]["cd"], rel=1e-6)
    assert val["val_fscore"] == pytest.approx(single["mean"]["fscore"], rel=1e-6)


def test_image_weights_reach_the_image_encoder(shards, tmp_path):
    """A torchvision-style resnet18 file (layer4/fc included) loads into the paper preset's
    encoder; with an lr far below float32 resolution (0 is refused) one step leaves the loaded
    weights in the checkpoint unchanged."""
    from xmfnet.image_encoder import ResNetTrunk

    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(v.shape, generator=g) if v.is_floating_point() else v
             for k, v in ResNetTrunk().state_dict().items()}
    state["layer4.0.conv1.weight"] = torch.zeros(512, 256, 3, 3)
    state["fc.weight"] = torch.zeros(1000, 512)
    weights = tmp_path / "resnet18.pth"
    torch.save(state, weights)
    run = tmp_path / "paper"
    args = ["train", "--shards", str(shards / "shards"), "--out", str(run), "--epochs", "1",
            "--batch-size", "2", "--workers", "0", "--max-steps", "1", "--lr", "1e-30",
            "--image-weights", str(weights), "--no-progress"]
    result = CliRunner().invoke(xmf, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    model = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["model"]
    loaded = {k.split("backbone.", 1)[1]: v for k, v in model.items() if "backbone." in k}
    assert torch.equal(loaded["conv1.weight"], state["conv1.weight"])
    assert torch.equal(loaded["layer3.1.conv2.weight"], state["layer3.1.conv2.weight"])
    # The small preset's narrower encoder cannot take it: one clear error naming the file.
    result = CliRunner().invoke(xmf, args[:-1] + ["--preset", "small", "--out",
                                                  str(tmp_path / "small"), "--no-progress"])
    assert result.exit_code == 2 and "resnet18.pth" in result.output


def test_weakly_mode_trains_the_weak_network_of_the_chosen_size(shards, tmp_path):
    from xmfnet.config import get_config

    run = tmp_path / "weak"
    _train(shards, run, "--mode", "weak", "--max-steps", "1")
    saved = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["model_config"]
    assert saved == get_config("small-weak").to_dict()
    _train(shards, tmp_path / "uni", "--mode", "weak", "--unimodal", "--max-steps", "1")
    saved = torch.load(tmp_path / "uni" / "checkpoints" / "last.pt", weights_only=True)["model_config"]
    assert saved == get_config("small-weak", unimodal=True).to_dict()


def _reference_file(path, preset, seed=0, prefix=""):
    """A checkpoint in the authors' format (their keys and shapes) of random weights."""
    from xmfnet.checkpoints import to_reference
    from xmfnet.config import get_config
    from xmfnet.nn import XMFnet

    torch.manual_seed(seed)
    cfg = get_config(preset)
    state = to_reference(XMFnet(cfg).state_dict(), cfg)
    torch.save({"epoch": 7, "model_state_dict": {prefix + k: v for k, v in state.items()},
                "optimizer_state_dict": {}, "loss": torch.tensor(0.5)}, path)
    return state


def test_reference_checkpoint_imports_exports_and_evaluates(shards, tmp_path):
    ref = tmp_path / "ref.pth"
    state = _reference_file(ref, "paper", prefix="module.")
    ours = tmp_path / "ours.pt"
    result = CliRunner().invoke(xmf, ["import-checkpoint", str(ref), "--out", str(ours)])
    assert result.exit_code == 0, result.output
    assert "supervised network as preset paper, epoch 7" in result.output
    # eval takes the authors' file directly or its import; both give the same table.
    tables = []
    for ckpt, name in ((ref, "direct"), (ours, "imported")):
        result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(ckpt), "--shards", str(shards / "shards"),
                                          "--workers", "0", "--out", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        tables.append(json.loads((tmp_path / name / "metrics.json").read_text()))
    assert tables[0] == tables[1]
    back = tmp_path / "back.pth"
    result = CliRunner().invoke(xmf, ["export-checkpoint", str(ours), "--out", str(back)])
    assert result.exit_code == 0, result.output
    exported = torch.load(back, weights_only=True)
    assert exported["epoch"] == 7 and list(exported["model_state_dict"]) == list(state)
    assert all(torch.equal(exported["model_state_dict"][k], v) for k, v in state.items())


def test_complete_and_init_from_take_reference_checkpoints(shards, tmp_path):
    ref = tmp_path / "small.pth"  # the small preset has the authors' structure: it exports to their layout
    state = _reference_file(ref, "small", seed=3)
    view_dir = next((shards / "data" / "ShapeNetViPC-View" / "03001627").iterdir())
    partial = np.load(shards / "data" / "ShapeNetViPC-Partial" / "03001627" / view_dir.name / "partials.npy")[0]
    np.save(tmp_path / "p.npy", partial)
    result = CliRunner().invoke(xmf, ["complete", "--checkpoint", str(ref), "--partial", str(tmp_path / "p.npy"),
                                      "--image", str(view_dir / "rendering" / "00.png"),
                                      "--out", str(tmp_path / "done.ply")])
    assert result.exit_code == 0, result.output
    assert np.asarray(trimesh.load(tmp_path / "done.ply").vertices).shape == (512, 3)
    # Fine-tuning from it: with an lr far below float32 resolution (0 is refused) one step
    # leaves its weights in place.
    run = tmp_path / "tuned"
    result = _train(shards, run, "--init-from", str(ref), "--lr", "1e-30", "--max-steps", "1")
    assert "reference checkpoint" in result.output
    from xmfnet.checkpoints import to_reference
    from xmfnet.config import get_config

    model = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["model"]
    tuned = to_reference(model, get_config("small"))
    assert torch.equal(tuned["decoder.featmap.2.fc3.weight"], state["decoder.featmap.2.fc3.weight"])
    assert torch.equal(tuned["pc_encoder.conv4.0.weight"], state["pc_encoder.conv4.0.weight"])
    # Another network than the one trained, or a file that is no checkpoint: one clear error.
    paper = tmp_path / "paper.pth"
    _reference_file(paper, "paper")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    for bad, why in ((paper, "another network"), (junk, "not a readable torch checkpoint")):
        result = CliRunner().invoke(xmf, ["train", "--shards", str(shards / "shards"), "--out",
                                          str(tmp_path / f"x{bad.stem}"), "--preset", "small", "--workers", "0",
                                          "--batch-size", "2", "--init-from", str(bad), "--no-progress"])
        assert result.exit_code == 2 and bad.name in result.output and why in result.output, result.output
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(junk), "--shards", str(shards / "shards")])
    assert result.exit_code == 2 and "junk.pth" in result.output
    result = CliRunner().invoke(xmf, ["import-checkpoint", str(ref), "--variant", "weakly", "--out",
                                      str(tmp_path / "w.pt")])
    assert result.exit_code == 2 and "small.pth" in result.output and "weakly supervised network" in result.output


@pytest.mark.parametrize("mode,recipe", [("supervised", "paper"), ("weak", "paper"), ("weak", "reference-code")])
def test_a_run_stopped_mid_epoch_resumes_bit_identically(shards, tmp_path, mode, recipe):
    """k steps, stop, resume to the end == the same run uninterrupted: weights, optimizer
    state and the logged losses, for the supervised, the alternating weak and the weak schedule
    of two passes per epoch (stopped inside the L_PC pass, then inside the L_I pass)."""
    runs = {}
    opts = ("--mode", mode, "--recipe", recipe)
    for name, stops in (("straight", ()), ("stopped", ("2", "4"))):
        run = tmp_path / name
        for stop in stops:  # 3 batches per pass: within epoch 1 (its L_PC pass), then epoch 2 (or the L_I pass)
            _train(shards, run, *opts, "--max-steps", stop)
        _train(shards, run, *opts)
        runs[name] = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    a, b = runs["straight"], runs["stopped"]
    assert a["step"] == b["step"] > 4
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    for pid, state in a["optimizer"]["state"].items():
        assert all(torch.equal(v, b["optimizer"]["state"][pid][k]) for k, v in state.items())
    loss = [(r["step"], r["loss"]) for r in _steps(tmp_path / "straight")]
    assert loss == [(r["step"], r["loss"]) for r in _steps(tmp_path / "stopped")]


def test_reference_pairing_feeds_fps_of_the_padded_partial(shards, tmp_path):
    from vipcdata.streaming.pairs import REFERENCE_POINTS
    from xmfnet.config import get_config
    from xmfnet.nn import XMFnet
    from xmfnet.ops import sample_farthest_points
    from xmfnet.run import pair_config

    cfg = get_config("small")
    pairs = pair_config(cfg, "reference")
    assert pairs.points == REFERENCE_POINTS and pairs.sampling == "repeat"
    assert pair_config(cfg, "random").points == cfg.num_points
    # The network sees FPS(padded partial, num_points), as the authors' script feeds it.
    model = XMFnet(cfg).eval()
    padded = torch.rand(2, REFERENCE_POINTS, 3)
    image = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(model(padded, image),
                                   model(sample_farthest_points(padded, cfg.num_points)[0], image))
    _train(shards, tmp_path / "ref", "--pairing", "reference", "--max-steps", "1")
    result = CliRunner().invoke(xmf, ["train", "--shards", str(shards / "shards"), "--out", str(tmp_path / "x"),
                                      "--steps-per-epoch", "5", "--workers", "0"])
    assert result.exit_code == 2 and "--steps-per-epoch" in result.output


def test_resume_refuses_changed_options_unless_allowed(shards, tmp_path):
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "2")
    args = ["train", "--shards", str(shards / "shards"), "--out", str(run), "--preset", "small", "--epochs", "2",
            "--workers", "0", "--no-progress", "--lr", "5e-4", "--batch-size", "2", "--milestones", "1"]
    result = CliRunner().invoke(xmf, args)
    assert result.exit_code == 2
    for change in ("lr: 0.001 -> 0.0005", "batch_size: 4 -> 2", "milestones: (25, 125) -> (1,)"):
        assert change in result.output, result.output
    assert "--allow-changes" in result.output
    result = CliRunner().invoke(xmf, [*args[:5], "--preset", "paper", *args[7:]])  # another network
    assert result.exit_code == 2 and "another network" in result.output and "token_dim: 64 -> 256" in result.output
    # the first resume stops before a step (its --max-steps reached), the second goes on
    for stop in ("2", "3"):
        result = CliRunner().invoke(xmf, args + ["--allow-changes", "--max-steps", stop], catch_exceptions=False)
        assert result.exit_code == 0, result.output
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    override = [r for r in records if r["kind"] == "override"]
    assert len(override) == 1 and override[0]["step"] == 2 and "lr: 0.001 -> 0.0005" in override[0]["changes"]
    step3 = next(r for r in records if r["kind"] == "step" and r["step"] == 3)
    assert step3["lr"] == pytest.approx(5e-4)  # epoch 1 (0-based 0) is before the new milestone
    ckpt = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["train_config"]["lr"] == 5e-4 and ckpt["scheduler"]["base_lrs"] == [5e-4]


def test_reference_code_recipe_runs_its_schedule(shards, tmp_path):
    """--recipe reference-code in weak mode: a full L_PC pass, then a full L_I pass per epoch, at
    a constant 1e-4, the authors' initialisation, doubled batches and their loss forms."""
    run = tmp_path / "ref"
    _train(shards, run, "--mode", "weak", "--recipe", "reference-code", "--epochs", "1", "--batch-size", "4")
    steps = _steps(run)
    assert [r["phase"] for r in steps] == ["pc"] * 3 + ["image"] * 3
    assert all(r["lr"] == pytest.approx(1e-4) for r in steps)
    cfg = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["train_config"]
    assert (cfg["recipe"], cfg["weak_batch"], cfg["weak_schedule"], cfg["init"], cfg["render_error"]) == \
        ("reference-code", "doubled", "passes", "reference", "mse")
    assert cfg["milestones"] == () and cfg["wcd_squared"] and cfg["dcd_count_power"] == 0.5
    assert (cfg["render_profile"], cfg["render_points_per_pixel"], cfg["render_value"]) == ("linear", 16, 0.8)
    paper = tmp_path / "paper"
    _train(shards, paper, "--epochs", "1")
    cfg = torch.load(paper / "checkpoints" / "last.pt", weights_only=True)["train_config"]
    assert (cfg["recipe"], cfg["lr"], cfg["milestones"], cfg["init"]) == ("paper", 1e-3, (25, 125), "default")


def test_torchrun_run_stopped_mid_epoch_resumes_bit_identically(shards, tmp_path):
    """Under torchrun (2 ranks, gloo): stopped after 1 of the 3 steps of epoch 1 and resumed, the
    run ends with the weights and optimizer state of the uninterrupted one."""
    import os
    import subprocess
    import sys

    def torchrun(out, port, *extra):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}",
               "-m", "xmfnet.cli", "train", "--shards", str(shards / "shards"), "--out", str(out), "--preset", "small",
               "--mode", "weak", "--epochs", "2", "--batch-size", "2", "--workers", "1", "--no-progress", *extra]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert proc.returncode == 0, proc.stderr[-3000:]

    torchrun(tmp_path / "straight", 29541)
    torchrun(tmp_path / "stopped", 29542, "--max-steps", "1")
    torchrun(tmp_path / "stopped", 29543)
    a, b = (torch.load(tmp_path / n / "checkpoints" / "last.pt", weights_only=True) for n in ("straight", "stopped"))
    assert a["step"] == b["step"] == 6 and a["world_size"] == b["world_size"] == 2
    assert all(torch.equal(v, b["model"][k]) for k, v in a["model"].items())
    assert all(torch.equal(v, b["optimizer"]["state"][p][k]) for p, s in a["optimizer"]["state"].items()
               for k, v in s.items())
    assert [r["loss"] for r in _steps(tmp_path / "straight")] == [r["loss"] for r in _steps(tmp_path / "stopped")]


def test_one_category_vocabulary_from_generate_to_eval(tmp_path):
    """A custom category with an underscore and capitals, and a ViPC name in another case, are
    the same categories in vipc generate, vipc shard, xmfnet train and xmfnet eval."""
    from vipcdata import layout
    from vipcdata.cli import main as vipc

    meshes = tmp_path / "scans"
    meshes.mkdir()
    for i, extents in enumerate([(1, 2, 0.5), (1, 1, 1), (2, 0.5, 0.5), (0.4, 1, 2)]):
        trimesh.creation.box(extents).export(meshes / f"scan{i}.obj")
    tiny = ["--views", "3", "--size", "64", "--points", "256", "--workers", "1", "--no-progress"]
    data = tmp_path / "data"
    result = CliRunner().invoke(vipc, ["generate", "--meshes", str(meshes), "--category", "My_Chairs",
                                       "--out", str(data), *tiny])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(vipc, ["generate", "--procedural", "Chair:2", "--out", str(tmp_path / "proc"), *tiny])
    assert result.exit_code == 0, result.output
    assert {k.synset for k in layout.complete_objects(data)} == {"my_chairs"}
    assert layout.category_id("CHAIR") == layout.category_id("03001627") == "03001627"
    assert layout.category_id("Plane") == "02691156" and layout.category_id(" MY_chairs ") == "my_chairs"
    shards = tmp_path / "shards"
    result = CliRunner().invoke(vipc, ["shard", "--src", str(data), "--out", str(shards), "--categories", "MY_CHAIRS",
                                       "--image-size", "0", "--no-progress"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((shards / "train.json").read_text())
    assert set(manifest["categories"]) == {"my_chairs"}
    run = tmp_path / "run"
    result = CliRunner().invoke(xmf, ["train", "--shards", str(shards), "--out", str(run), "--preset", "small",
                                      "--categories", "my_Chairs", "--epochs", "1", "--batch-size", "2",
                                      "--workers", "0", "--no-progress"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--shards",
                                      str(shards), "--categories", "My_Chairs", "--workers", "0",
                                      "--out", str(tmp_path / "ev")])
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["overall"]["n"] > 0
    for cmd in (["train", "--shards", str(shards), "--out", str(tmp_path / "x"), "--categories", "chair"],
                ["eval", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--shards", str(shards),
                 "--categories", "lamp"]):
        result = CliRunner().invoke(xmf, cmd)
        assert result.exit_code == 2 and "no objects of" in result.output and "my_chairs" in result.output


def test_realism_in_training_and_evaluation(shards, tmp_path, monkeypatch):
    """--realism reaches the batches the trainer and the evaluation see; a perturbed evaluation
    scores differently from the clean one, deterministically; --silhouette-source threshold
    gives the rendering loss the binarised image."""
    from xmfnet.objectives import Objectives

    seen = []
    real = Objectives.image

    def spy(self, batch):
        seen.append((batch["image"].clone(), batch["silhouette"].clone()))
        return real(self, batch)

    monkeypatch.setattr(Objectives, "image", spy)
    _train(shards, tmp_path / "weak", "--mode", "weak", "--max-steps", "2", "--realism",
           "backgrounds", "--silhouette-source", "threshold")
    image, sil = seen[0]
    assert sil.mean() > 0.95  # the image binarised: the textured background counts as object
    run = tmp_path / "run"
    _train(shards, run, "--max-steps", "2")
    ckpt = str(run / "checkpoints" / "last.pt")
    scores = {}
    for name, realism in (("clean", "none"), ("occ", "occluders,lighting"),
                          ("occ2", "occluders,lighting")):
        result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                          str(shards / "shards"), "--split", "train",
                                          "--workers", "0", "--realism", realism,
                                          "--out", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        scores[name] = json.loads((tmp_path / name / "metrics.json").read_text())["mean"]
    assert scores["occ"] == scores["occ2"] and scores["occ"] != scores["clean"]
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                      str(shards / "shards"), "--realism", "fog"])
    assert result.exit_code == 2 and "unknown realism" in result.output


def test_small_2048_presets_train_with_the_protocols_output_size(shards, tmp_path):
    from xmfnet.config import get_config
    from xmfnet.inference import load_model

    for mode, preset in (("supervised", "small-2048"), ("weak", "small-2048-weak")):
        run = tmp_path / mode
        _train(shards, run, "--preset", "small-2048", "--mode", mode, "--max-steps", "1")
        saved = torch.load(run / "checkpoints" / "last.pt", weights_only=True)["model_config"]
        assert saved == get_config(preset).to_dict()
        model = load_model(run / "checkpoints" / "last.pt")
        out = model(torch.rand(2, 512, 3), torch.rand(2, 3, 64, 64))
        assert out.shape == (2, 2048, 3)


def test_sensor_partials_from_a_clean_trees_depth_shards(tmp_path):
    """--sensor in eval scores a clean tree's depth shards exactly as the --sensor tree's own
    shards; train takes it with fresh noise per epoch; shards without depth maps or an unknown
    sensor get one error each."""
    from vipcdata.sensors import PRESETS

    tasks = procedural_tasks([("chair", 2), ("airplane", 2)], seed=0)
    cfg = dict(views=3, size=64, points=256, partial_method="depth")
    for name, sensor in (("clean", None), ("kinect", PRESETS["kinect-like"])):
        generate(tasks, tmp_path / name, GenerateConfig(**cfg, sensor=sensor), progress=False,
                 log=lambda m: None)
        shard_tree(tmp_path / name, tmp_path / name / "shards",
                   ShardConfig(image_size=0, depth=name == "clean"), progress=False,
                   log=lambda m: None)
    run = tmp_path / "run"
    _train(tmp_path / "clean", run, "--max-steps", "2", "--sensor", "kinect-like",
           "--sensor-noise", "per-epoch")
    ckpt = str(run / "checkpoints" / "last.pt")

    def evaluate(tree, *extra):
        out = tmp_path / f"eval-{tree}-{len(extra)}"
        result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                          str(tmp_path / tree / "shards"), "--split", "train",
                                          "--workers", "0", "--out", str(out), *extra])
        assert result.exit_code == 0, result.output
        return json.loads((out / "metrics.json").read_text())

    sensed = evaluate("clean", "--sensor", "kinect-like")
    assert sensed == evaluate("kinect") and sensed != evaluate("clean")
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                      str(tmp_path / "kinect" / "shards"), "--split", "train",
                                      "--sensor", "kinect-like"])
    assert result.exit_code == 2 and "no depth maps" in result.output
    assert "vipc shard --depth" in result.output
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", ckpt, "--shards",
                                      str(tmp_path / "clean" / "shards"), "--sensor", "kinect"])
    assert result.exit_code == 2 and "--sensor must be one of" in result.output
    for command in ("train", "eval"):
        assert "--sensor" in CliRunner().invoke(xmf, [command, "--help"]).output


def test_eval_scores_the_protocols_gt_of_a_release_like_tree(release_like_shards, tmp_path):
    """3,500-point GTs: the default scores their FPS-2048 subset and says so; --gt stored
    scores every point, named as such; the table's do-nothing rows name their points."""
    _, shards = release_like_shards
    ckpt = tmp_path / "ref.pth"
    _reference_file(ckpt, "small")
    split = "train" if (shards / "train.json").is_file() else "test"
    out = {}
    for gt in ("protocol", "stored"):
        result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(ckpt), "--shards", str(shards),
                                          "--split", split, "--workers", "0", "--pairing", "reference-aligned",
                                          "--gt", gt, "--out", str(tmp_path / gt)])
        assert result.exit_code == 0, result.output
        out[gt] = (json.loads((tmp_path / gt / "metrics.json").read_text()),
                   (tmp_path / gt / "metrics.md").read_text(), result.output)
    (p, p_md, p_out), (s, s_md, _) = out["protocol"], out["stored"]
    assert (p["gt"], p["gt_points"], p["gt_stored_points"]) == ("protocol", [2048], [3500])
    assert (s["gt"], s["gt_points"]) == ("stored", [3500])
    assert p_md.startswith("Scored against the protocol's GT: 2,048 points by farthest point sampling from index 0")
    assert s_md.startswith("Scored against the GT as stored (3,500 points)")
    assert "Scored against the protocol's GT" in p_out
    assert p["mean"]["cd"] != pytest.approx(s["mean"]["cd"], rel=1e-3)
    assert p["baseline"]["mean"]["fscore"] != pytest.approx(s["baseline"]["mean"]["fscore"], abs=1e-3)
    # the stored partials (2,500 points) brought to the small network's 512 output points
    assert p["baseline"]["points"] == [2500] and p["input_baseline"]["points"] == [512]
    assert "the stored partial as completion (2,500 points" in p_md
    rows = [json.loads(x) for x in (tmp_path / "protocol" / "samples.jsonl").read_text().splitlines()]
    assert rows and all(r["view_partial"] == r["view_image"] for r in rows)  # reference-aligned


def test_eval_under_torchrun_gathers_the_single_process_table(shards, tmp_path):
    """`xmfnet eval` under torchrun with 2 processes: each scores its share, rank 0 writes the
    one table, equal to the single process's (metrics and per-sample rows)."""
    from ddp_launch import run, torchrun_args

    run_dir = tmp_path / "run"
    _train(shards, run_dir, "--max-steps", "2")
    ckpt = str(run_dir / "checkpoints" / "last.pt")
    args = ["eval", "--checkpoint", ckpt, "--shards", str(shards / "shards"), "--split", "train",
            "--workers", "0", "--batch-size", "4", "--device", "cpu"]
    single = CliRunner().invoke(xmf, args + ["--out", str(tmp_path / "single")])
    assert single.exit_code == 0, single.output
    proc = run(torchrun_args(2) + ["-m", "xmfnet.cli", *args, "--out", str(tmp_path / "ddp")], tmp_path,
               timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in ("metrics.json", "samples.jsonl", "metrics.md"):
        assert (tmp_path / "ddp" / name).read_text() == (tmp_path / "single" / name).read_text(), name
    assert proc.stdout.count("CD x1e3") == 1  # one table, from rank 0


def test_eval_with_world_size_but_no_launcher_is_one_line(shards, tmp_path, monkeypatch):
    """RANK / WORLD_SIZE without torchrun's rendezvous: a one-line refusal, not 1/world of the
    pairs scored silently."""
    run_dir = tmp_path / "run"
    _train(shards, run_dir, "--max-steps", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.delenv("MASTER_PORT", raising=False)
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(run_dir / "checkpoints" / "last.pt"),
                                      "--shards", str(shards / "shards"), "--workers", "0",
                                      "--out", str(tmp_path / "e")])
    assert result.exit_code == 2, result.output
    assert "WORLD_SIZE=2 is set but MASTER_ADDR" in result.output
    assert not (tmp_path / "e").exists()
