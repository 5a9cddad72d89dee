import json

import numpy as np
import pytest
import torch
from _reference import naive_farthest_point_indices

from xmfnet import (
    TrainConfig,
    Trainer,
    XMFnet,
    complete,
    completion_metrics,
    evaluate_model,
    get_config,
    load_model,
)
from xmfnet.evaluate import EvalReport
from xmfnet.synthetic import make_batch
from xmfnet.refine import RefineSpec, refine_to_partial
from xmfnet.validation import validate


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return XMFnet(get_config("small"))


def eval_data():
    return [make_batch(3, seed=s, categories=("02691156", "04530566"), views=(s, s + 1, s + 2)) for s in range(3)]


def test_a_report_without_precision_and_recall_still_summarises():
    # rows as a report written before precision and recall were kept (tools/check/reference_eval.py)
    rows = [{"category": "02691156", "model": f"m{i}", "view_partial": 0, "view_image": 1,
             "cd": float(i), "fscore": 0.5} for i in range(2)]
    report = EvalReport(rows)
    assert report.summary()["mean"] == {"cd": 0.5, "fscore": 0.5}
    assert "| 0.500 | 0.500 |  |  |" in report.to_markdown()


def test_evaluate_matches_metrics_and_is_order_independent(model):
    data = eval_data()
    report = evaluate_model(model, data)
    assert len(report.samples) == 9
    assert model.training  # mode restored
    # per-sample values are the protocol metrics of the eval-mode prediction
    model.eval()
    with torch.no_grad():
        m = completion_metrics(model(data[0]["partial"], data[0]["image"]), data[0]["gt"])
    model.train()
    first = [s for s in report.samples if s["model"].startswith("obj0_")]
    assert [s["cd"] for s in first] == pytest.approx(m["cd"].tolist())
    assert [s["fscore"] for s in first] == pytest.approx(m["fscore"].tolist())
    for k in ("precision", "recall"):
        assert [s[k] for s in first] == pytest.approx(m[k].tolist())
    # the F-score of the means' precision and recall is not the mean F, but each mean is its rows'
    cats = report.summary()["per_category"]
    for cat, c in cats.items():
        rows = [s for s in report.samples if s["category"] == cat]
        assert c["recall"] == pytest.approx(np.mean([s["recall"] for s in rows]))
    assert report.summary()["mean"]["precision"] == pytest.approx(np.mean([c["precision"] for c in cats.values()]))

    again = evaluate_model(model, list(reversed(data)))
    assert again.summary() == report.summary()
    # The network-input row: the partial fed to the network (512 points, the output's count)
    # scored as the completion. These batches carry no stored partial: no stored-partial row.
    b = completion_metrics(data[0]["partial"], data[0]["gt"])
    assert [s["input_cd"] for s in first] == pytest.approx(b["cd"].tolist())
    assert [s["input_precision"] for s in first] == pytest.approx(b["precision"].tolist())
    summary = report.summary()
    per_cat = summary["input_baseline"]["per_category"]
    assert set(per_cat) == set(summary["per_category"])
    assert summary["input_baseline"]["mean"]["cd"] == pytest.approx(np.mean([c["cd"] for c in per_cat.values()]))
    assert summary["input_baseline"]["points"] == [512]
    assert "baseline: the network's input as completion (512 points" in report.to_markdown()
    assert not summary["baseline"]["per_category"] and summary["baseline"]["mean"] is None
    assert "stored partial" not in report.to_markdown()
    # Without them (training's validation): the same model rows, no baseline anywhere.
    bare = evaluate_model(model, data, baseline=False)
    assert [s["cd"] for s in bare.samples] == [s["cd"] for s in report.samples]
    assert not bare.summary()["input_baseline"]["per_category"]
    assert "baseline" not in bare.to_markdown()


def test_the_refinement_is_applied_before_the_metrics(model):
    """With a RefineSpec on, each completion is refined against the network's input and then
    scored; the do-nothing rows and the report say so; off, nothing changes."""
    data = eval_data()
    spec = RefineSpec(snap=0.1, method="mean", neighbours=4)
    report = evaluate_model(model, data, refine=spec)
    model.eval()
    with torch.no_grad():
        raw = model(data[0]["partial"], data[0]["image"])
    model.train()
    m = completion_metrics(refine_to_partial(data[0]["partial"], raw, 0.1, "mean", 4), data[0]["gt"])
    first = [s for s in report.samples if s["model"].startswith("obj0_")]
    assert [s["cd"] for s in first] == pytest.approx(m["cd"].tolist())
    plain = evaluate_model(model, data)
    assert [s["cd"] for s in report.samples] != [s["cd"] for s in plain.samples]
    assert [s["input_cd"] for s in report.samples] == [s["input_cd"] for s in plain.samples]
    assert report.summary()["refine"] == {"snap": 0.1, "method": "mean", "neighbours": 4}
    assert plain.summary()["refine"] is None and "refined" not in plain.to_markdown()
    assert "points within 0.1 of the network's input moved onto it by mean (k = 4)" in report.to_markdown()


def test_partial_baseline_sizes():
    from xmfnet.evaluate import partial_baseline
    from xmfnet.ops import sample_farthest_points

    p = torch.rand(2, 700, 3)
    torch.testing.assert_close(partial_baseline(p, 512), sample_farthest_points(p, 512)[0])
    assert partial_baseline(p, 700) is p
    tiled = partial_baseline(p[:, :300], 512)
    assert tiled.shape == (2, 512, 3) and torch.equal(tiled[:, 300:], p[:, :212])


def test_protocol_gt_is_fps_2048_of_a_larger_gt(model):
    """GTs of 3,500 points (the release's count) are scored as their FPS-2048 subset from
    index 0; ``gt="stored"`` scores all of them, and the two differ."""
    data = [make_batch(2, n_gt=3500, seed=s) for s in range(2)]
    protocol = evaluate_model(model, data)
    stored = evaluate_model(model, data, gt="stored")
    model.eval()
    with torch.no_grad():
        for batch, rows_p, rows_s in zip(data, (protocol.samples[:2], protocol.samples[2:]),
                                         (stored.samples[:2], stored.samples[2:])):
            pred = model(batch["partial"], batch["image"])
            subset = torch.stack([g[naive_farthest_point_indices(g.numpy(), 2048)] for g in batch["gt"]])
            want = completion_metrics(pred, subset)
            assert [r["cd"] for r in rows_p] == pytest.approx(want["cd"].tolist(), rel=1e-6)
            assert [r["fscore"] for r in rows_p] == pytest.approx(want["fscore"].tolist())
            every = completion_metrics(pred, batch["gt"])
            assert [r["cd"] for r in rows_s] == pytest.approx(every["cd"].tolist(), rel=1e-6)
            # The do-nothing rows are scored against the same GT as the model.
            base = completion_metrics(batch["partial"], subset)
            assert [r["input_fscore"] for r in rows_p] == pytest.approx(base["fscore"].tolist())
    model.train()
    for a, b in zip(protocol.samples, stored.samples):
        assert a["cd"] != pytest.approx(b["cd"], rel=1e-3)
    sp, ss = protocol.summary(), stored.summary()
    assert (sp["gt"], sp["gt_points"], sp["gt_stored_points"]) == ("protocol", [2048], [3500])
    assert (ss["gt"], ss["gt_points"], ss["gt_stored_points"]) == ("stored", [3500], [3500])
    assert "2,048 points by farthest point sampling from index 0 of the stored 3,500" in protocol.to_markdown()
    assert "the GT as stored (3,500 points)" in stored.to_markdown()
    # A GT of at most 2,048 points is the protocol's GT as it is.
    small = [make_batch(2, n_gt=1000)]
    assert evaluate_model(model, small).summary()["per_category"] == \
        evaluate_model(model, small, gt="stored").summary()["per_category"]
    with pytest.raises(ValueError, match="gt must be one of"):
        evaluate_model(model, small, gt="all")


def test_the_stored_partial_row_scores_the_partial_as_stored(model):
    """The main baseline is ``partial_stored`` (all the stored points, brought to the output's
    count); the network's input is the second row."""
    g = torch.Generator().manual_seed(3)
    batch = make_batch(2, seed=3)
    stored = torch.cat([batch["partial"], torch.rand(2, 300, 3, generator=g) - 0.5], 1)  # 812 points
    batch.update(partial_stored=stored, partial_stored_points=torch.tensor([812, 812]))
    report = evaluate_model(model, [batch])
    want = completion_metrics(torch.stack([c[naive_farthest_point_indices(c.numpy(), 512)] for c in stored]), batch["gt"])
    assert [r["baseline_cd"] for r in report.samples] == pytest.approx(want["cd"].tolist(), rel=1e-6)
    inp = completion_metrics(batch["partial"], batch["gt"])
    assert [r["input_cd"] for r in report.samples] == pytest.approx(inp["cd"].tolist(), rel=1e-6)
    s = report.summary()
    assert s["baseline"]["points"] == [812] and s["input_baseline"]["points"] == [512]
    md = report.to_markdown()
    assert md.index("the stored partial as completion (812 points") < md.index("the network's input as completion")


def test_release_like_tree_protocol_gt_and_stored_partial(release_like_shards):
    """On a tree with 3,500-point GTs: the batches carry all of them (normalised with all of
    them), the evaluation scores the FPS-2048 subset from index 0 (independently computed from
    the .dat files), the stored partial row scores the stored partial FPS-reduced from index 0
    to the completion's count, and skipping the subsampling would change the table."""
    import pickle

    from vipcdata.loaders import ShardStream, StreamConfig
    from vipcdata.pairs import PairConfig

    tree, shards = release_like_shards
    cfg = get_config("small-2048")
    torch.manual_seed(0)
    net = XMFnet(cfg)
    pairs = PairConfig(policy="aligned", points=cfg.num_points, image_size=cfg.image_size,
                       stored_partial_points=cfg.output_points)
    split = "train" if (shards / "train.json").is_file() else "test"
    stream = ShardStream(str(shards / f"{split}.json"),
                         StreamConfig(batch_size=3, mode="once", shuffle=False, pairs=pairs))
    batches = list(stream)
    protocol = evaluate_model(net, batches)
    every = evaluate_model(net, batches, gt="stored")
    assert len(protocol.samples) >= 3
    net.eval()
    rows = {(r["model"], r["view_partial"]): r for r in protocol.samples}
    with torch.no_grad():
        for batch in batches:
            assert batch["gt"].shape[1] == 3500 and batch["partial_stored"].shape[1] == 2048
            pred = net(batch["partial"], batch["image"])
            for b in range(len(pred)):
                syn, mod, v = batch["category"][b], batch["model"][b], int(batch["view_partial"][b])
                gt = pickle.load(open(tree / "ShapeNetViPC-GT" / syn / mod / f"{v:02d}.dat", "rb"))
                part = pickle.load(open(tree / "ShapeNetViPC-Partial" / syn / mod / f"{v:02d}.dat", "rb"))
                mean = gt.astype(np.float64).mean(0)
                scale = np.linalg.norm(gt - mean, axis=1).max()
                gt_n, part_n = (gt - mean) / scale, (part - mean) / scale
                assert len(part_n) == 2500 and int(batch["partial_stored_points"][b]) == 2500
                want_part = part_n[naive_farthest_point_indices(part_n, 2048)]
                # Same points (near-ties in float32 may swap two of them in the order).
                got = batch["partial_stored"][b].numpy()
                np.testing.assert_allclose(got[np.lexsort(got.T)], want_part[np.lexsort(want_part.T)], atol=2e-6)
                subset = torch.from_numpy(gt_n[naive_farthest_point_indices(gt_n, 2048)]).float()[None]
                m = completion_metrics(pred[b:b + 1], subset)
                r = rows[(mod, v)]
                assert r["cd"] == pytest.approx(m["cd"].item(), rel=1e-4)
                assert r["fscore"] == pytest.approx(m["fscore"].item(), abs=1e-6)
                base = completion_metrics(torch.from_numpy(want_part).float()[None], subset)
                assert r["baseline_fscore"] == pytest.approx(base["fscore"].item(), abs=2e-3)
                assert r["baseline_cd"] == pytest.approx(base["cd"].item(), rel=1e-3)
    sp, se = protocol.summary(), every.summary()
    assert sp["gt_points"] == [2048] and sp["gt_stored_points"] == [3500]
    assert sp["mean"]["cd"] != pytest.approx(se["mean"]["cd"], rel=1e-3)
    assert sp["baseline"]["mean"]["fscore"] != pytest.approx(se["baseline"]["mean"]["fscore"], abs=1e-3)
    # The stored partial (2,500 points) scores above the network's 512-point input.
    assert sp["baseline"]["mean"]["fscore"] > sp["input_baseline"]["mean"]["fscore"]


def test_summary_aggregation_by_hand():
    rows = [("a", "m1", 0, 1.0, 0.5), ("a", "m1", 1, 3.0, 0.7), ("a", "m2", 1, 5.0, 0.9), ("b", "m3", 2, 10.0, 0.1)]
    report = EvalReport([{"category": c, "model": m, "view_partial": v, "view_image": v, "cd": cd, "fscore": f}
                         for c, m, v, cd, f in rows])
    s = report.summary()
    assert s["per_category"]["a"]["cd"] == pytest.approx(3.0) and s["per_category"]["a"]["n"] == 3
    assert s["mean"]["cd"] == pytest.approx((3.0 + 10.0) / 2)  # over categories
    assert s["overall"]["cd"] == pytest.approx(19.0 / 4)  # over samples
    assert s["mean"]["fscore"] == pytest.approx((0.7 + 0.1) / 2)
    view = s["per_view"]["a"]
    assert view["views"]["0"]["cd"] == 1.0 and view["views"]["1"]["cd"] == pytest.approx(4.0)
    assert (view["best_view"], view["worst_view"]) == (0, 1)
    assert view["mean_cd"] == pytest.approx(2.5)


def test_report_files(model, tmp_path):
    report = evaluate_model(model, eval_data())
    paths = report.save(tmp_path)
    summary = json.loads(paths["json"].read_text())
    assert set(summary["per_category"]) == {"02691156", "04530566"}
    assert summary["per_category"]["02691156"]["name"] == "airplane"
    md = paths["markdown"].read_text()
    assert "| airplane | 02691156 |" in md and "| watercraft | 04530566 |" in md and "mean (over categories)" in md
    assert len(paths["samples"].read_text().splitlines()) == 9


def test_complete_from_checkpoint(tmp_path):
    tr = Trainer(get_config("small"), TrainConfig(), progress=False)
    tr.train_step(make_batch(2))
    path = tr.save_checkpoint(tmp_path / "model.pt")
    loaded = load_model(path)
    assert not loaded.training
    batch = make_batch(1, seed=5)
    partial = batch["partial"][0, :300].numpy()  # fewer points than num_points: tiled
    image = (batch["image"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    out = complete(path, partial, image)
    assert out.shape == (512, 3) and out.dtype == torch.float32
    tiled = torch.from_numpy(np.concatenate([partial, partial])[:512])[None]
    img = torch.from_numpy(image.astype(np.float32) / 255).permute(2, 0, 1)[None]
    with torch.no_grad():
        torch.testing.assert_close(out, loaded(tiled, img)[0])
    torch.testing.assert_close(complete(loaded, partial, img[0]), out)
    with pytest.raises(ValueError):
        complete(loaded, partial, None)


def test_validation_during_training_scores_the_protocols_gt(tmp_path):
    tr = Trainer(get_config("small"), TrainConfig(), tmp_path, progress=False)
    data = [make_batch(2, n_gt=3500, seed=4)]
    val = validate(tr.model, data, tr.ctx, tr.device)
    assert val["val_cd"] == pytest.approx(evaluate_model(tr.model, data).summary()["mean"]["cd"])
    assert val["val_cd"] != pytest.approx(evaluate_model(tr.model, data, gt="stored").summary()["mean"]["cd"], rel=1e-3)
