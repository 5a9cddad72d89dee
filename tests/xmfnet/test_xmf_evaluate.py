import json

import numpy as np
import pytest
import torch
from xmf_helpers import make_batch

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


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return XMFnet(get_config("small"))


def eval_data():
    return [make_batch(3, seed=s, categories=("02691156", "04530566"), views=(s, s + 1, s + 2)) for s in range(3)]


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

    again = evaluate_model(model, list(reversed(data)))
    assert again.summary() == report.summary()
    # The baseline: the partial itself (512 points, the output's count) scored as the completion.
    b = completion_metrics(data[0]["partial"], data[0]["gt"])
    assert [s["baseline_cd"] for s in first] == pytest.approx(b["cd"].tolist())
    summary = report.summary()
    per_cat = summary["baseline"]["per_category"]
    assert set(per_cat) == set(summary["per_category"])
    assert summary["baseline"]["mean"]["cd"] == pytest.approx(np.mean([c["cd"] for c in per_cat.values()]))
    assert "baseline: the partial as completion" in report.to_markdown()
    # Without it (training's validation): the same model rows, no baseline anywhere.
    bare = evaluate_model(model, data, baseline=False)
    assert [s["cd"] for s in bare.samples] == [s["cd"] for s in report.samples]
    assert not bare.summary()["baseline"]["per_category"]
    assert "baseline" not in bare.to_markdown()


def test_partial_baseline_sizes():
    from xmfnet.evaluate import partial_baseline
    from xmfnet.ops import sample_farthest_points

    p = torch.rand(2, 700, 3)
    torch.testing.assert_close(partial_baseline(p, 512), sample_farthest_points(p, 512)[0])
    assert partial_baseline(p, 700) is p
    tiled = partial_baseline(p[:, :300], 512)
    assert tiled.shape == (2, 512, 3) and torch.equal(tiled[:, 300:], p[:, :212])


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
