"""tools/studies/reproduce.py --quick: data, every ablation at two seeds, tables, figures, resuming."""

import json

import cv2
import pytest
from tool_loader import load_tool


def reproduce_tool():
    return load_tool("studies/reproduce.py")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tool = reproduce_tool()
    out = tmp_path_factory.mktemp("study")
    assert tool.main(["--out", str(out), "--quick", "--threads", "1"]) == 0
    return tool, out


def test_quick_study_has_every_row_and_column(study):
    tool, out = study
    md = (out / "RESULTS.md").read_text()
    data = json.loads((out / "results.json").read_text())
    names = [a.name for a in tool.ABLATIONS]
    assert data["runs_done"] == data["runs_planned"] == len(names) * 2
    assert sorted(data["rows"]) == sorted(names)
    assert sorted(data["categories"].values()) == ["airplane", "chair"]
    for name, row in data["rows"].items():
        cd, sd, n = row["cd"]
        assert n == 2 and cd > 0 and sd >= 0, name
        assert 0 <= row["fscore"][0] <= 1
        assert row["best_view_cd"][0] <= cd <= row["worst_view_cd"][0]
        assert sorted(row["per_view_cd"], key=int) == ["0", "1", "2", "3"]
        assert set(row["per_category"]) == set(data["categories"])
    assert data["baseline"]["cd"] > 0 and 0 < data["baseline"]["fscore"] < 1
    assert len(data["directions"]) == len(tool.DIRECTIONS)
    for d in data["directions"]:  # each verdict is the stated threshold's on its own numbers
        assert d["verdict"] == tool.verdict(d["difference"], d["pooled_std"]), d
        assert f"| {d['verdict']} |" in md
    assert f"at least {tool.VERDICT_STD:g} pooled seed standard deviations" in md
    # every method row of the three tables, plus the partial-only row in each
    for a in tool.ABLATIONS:
        assert md.count(f"| {a.label} |") == 3, a.label
    assert md.count("| partial only: the stored partial (all its points)") == 3
    assert md.count("| partial only: the network's input") == 3
    assert data["input_baseline"]["cd"] > 0 and 0 < data["input_baseline"]["fscore"] < 1
    assert "| method | airplane | chair |" in md
    assert "Not finished" not in md
    # runs differ: seeds and ablations are really different trainings
    cds = {(r, s): json.loads((out / "runs" / r / f"seed{s}" / "result.json").read_text())["summary"]["mean"]["cd"]
           for r in names for s in (0, 1)}
    assert len(set(cds.values())) == len(cds)
    for png in ("completions.png", "curves.png", "per_view.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.std() > 0, png
    # completions: image, partial, one column per ablation, ground truth; a row per category
    img = cv2.imread(str(out / "completions.png"))
    assert img.shape[1] == 160 * (len(names) + 3) and img.shape[0] == 160 * 2


def test_rerun_skips_finished_runs_and_resumes_an_unfinished_one(study, monkeypatch):
    tool, out = study
    before = (out / "RESULTS.md").read_text()
    built = []
    real = tool.build

    def counting(*args, **kwargs):
        built.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(tool, "build", counting)
    assert tool.main(["--out", str(out), "--quick", "--threads", "1"]) == 0
    assert built == []  # nothing trained again
    after = (out / "RESULTS.md").read_text()
    assert after.split("Wall time")[0] == before.split("Wall time")[0]
    assert after.split("\n", 2)[2] == before.split("\n", 2)[2]

    # an interrupted run (checkpoint, no result.json) is continued, not restarted
    run = out / "runs" / "sup-unimodal" / "seed1"
    old = json.loads((run / "result.json").read_text())
    log = (run / "train" / "metrics.jsonl").read_text()
    (run / "result.json").unlink()
    assert tool.main(["--out", str(out), "--quick", "--threads", "1", "--only", "sup-unimodal"]) == 0
    new = json.loads((run / "result.json").read_text())
    assert built == [1] and new["steps"] == old["steps"]
    assert (run / "train" / "metrics.jsonl").read_text() == log  # no step taken again
    assert new["summary"]["mean"]["cd"] == pytest.approx(old["summary"]["mean"]["cd"], rel=1e-5)


def test_paper_scale_dry_run_trains_the_authors_networks_per_category(study, tmp_path):
    """--scale paper on any shards with --max-steps: the GPU study's whole path on a CPU (the
    authors' networks at 2048 points and 224 px, one model per category, both loss steps)."""
    from xmfnet.config import XMFnetConfig, get_config

    tool, out = study
    dry = tmp_path / "dry"
    assert tool.main(["--out", str(dry), "--scale", "paper", "--shards", str(out / "shards"), "--threads", "1",
                      "--only", "sup-multimodal,weak-render", "--seeds", "0", "--max-steps", "2",
                      "--batch-size", "2"]) == 0
    data = json.loads((dry / "results.json").read_text())
    assert data["runs_done"] == data["runs_planned"] == 4  # 2 ablations x 2 categories
    for name, preset in (("sup-multimodal", "paper"), ("weak-render", "paper-weak")):
        for cat in ("airplane", "chair"):
            run = dry / "runs" / name / "seed0" / cat
            res = json.loads((run / "result.json").read_text())
            assert XMFnetConfig.from_dict(res["network"]) == get_config(preset), (name, cat)
            assert res["steps"] == 2 and res["training"]["batch_size"] == 2
            assert [c["name"] for c in res["summary"]["per_category"].values()] == [cat]  # its own model
            records = [json.loads(line) for line in (run / "train" / "metrics.jsonl").read_text().splitlines()]
            steps = [r for r in records if r["kind"] == "step"]
            phases = [s.get("phase", "supervised") for s in steps]
            assert phases == (["pc", "image"] if name == "weak-render" else ["supervised"] * 2), phases
            if name == "weak-render":  # the L_I step rendered at the image's 224 px
                assert steps[1]["render"] > 0


def test_bad_arguments_give_one_clear_error(tmp_path, capsys):
    tool = reproduce_tool()
    with pytest.raises(SystemExit):
        tool.main(["--out", str(tmp_path), "--shards", str(tmp_path / "nowhere")])
    assert "train.json not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tool.main(["--out", str(tmp_path), "--quick", "--only", "sup-bogus"])
    assert "unknown ablation" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tool.main(["--out", str(tmp_path), "--scale", "paper"])
    assert "needs --shards" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tool.main(["--out", str(tmp_path), "--quick", "--max-steps", "0"])
    assert "--max-steps must be at least 1" in capsys.readouterr().err


def test_direction_verdict_needs_the_stated_number_of_seed_deviations():
    """A difference of the right sign but within the seed spread is "unresolved", not "holds"."""
    tool = reproduce_tool()
    assert tool.VERDICT_STD == 2.0
    assert tool.verdict(+2.0, 1.0) == "holds"
    assert tool.verdict(+1.9, 1.0) == "unresolved"
    assert tool.verdict(+0.1, 0.01) == "holds"  # small but far outside the spread
    assert tool.verdict(-1.9, 1.0) == "unresolved"
    assert tool.verdict(-2.0, 1.0) == "reversed"
    assert tool.verdict(+5.0, 0.0) == "unresolved"  # one seed: no spread to compare with
    assert tool.verdict(+5.0, float("nan")) == "unresolved"
    assert tool.verdict(+1.0, 1.0, threshold=1.0) == "holds"
