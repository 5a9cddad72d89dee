"""tools/check/reference_parity.py's pass / fail decision: every compared quantity is a gate.

The comparison itself needs the authors' checkout and torchvision; the decision is a function of
its printed numbers, tested here on rows shaped as ``compare`` and ``compare_losses`` return them.
"""


import pytest
from tool_loader import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("check/reference_parity.py")


def row(**changes):
    base = {"variant": "supervised", "eval_max_abs_diff": 1e-7, "train_max_abs_diff": 2e-6,
            "running_stats_max_abs_diff": 1e-7, "grad_max_rel_diff": 0.04,
            "grad_worst_parameter": "decoder.mapping.2.weight"}
    return dict(base, **changes)


LOSSES = [("weighted Chamfer", 0.5, 0.5 + 1e-7), ("DCD", 0.9, 0.9)]
GATES = dict(tolerance=1e-4, grad_tolerance=0.1, stats_tolerance=1e-4)


def test_agreeing_numbers_pass(tool):
    assert tool.gate_failures([row(), row(variant="weak")], LOSSES, **GATES) == []


@pytest.mark.parametrize("key, value, named", [
    ("eval_max_abs_diff", 2e-4, "eval-mode output"),
    ("train_max_abs_diff", 2e-4, "train-mode output"),
    ("running_stats_max_abs_diff", 5e-3, "running statistics"),
    ("grad_max_rel_diff", 0.5, "gradient (relative) differs by 5.00e-01 (decoder.mapping.2.weight)"),
    ("grad_max_rel_diff", float("nan"), "gradient"),
])
def test_each_quantity_past_its_gate_fails_alone(tool, key, value, named):
    bad = tool.gate_failures([row(), row(variant="weak", **{key: value})], LOSSES, **GATES)
    assert len(bad) == 1 and bad[0].startswith("weak: ") and named in bad[0], bad


def test_gradient_and_statistics_gates_are_their_own(tool):
    bad = tool.gate_failures([row(grad_max_rel_diff=0.05, running_stats_max_abs_diff=5e-5)], LOSSES,
                             tolerance=1e-4, grad_tolerance=0.01, stats_tolerance=1e-5)
    assert [b.split(" differs")[0] for b in bad] == ["supervised: running statistics",
                                                     "supervised: gradient (relative)"]


def test_a_loss_past_its_gate_fails(tool):
    bad = tool.gate_failures([row()], [("DCD", 0.9, 0.9 + 1e-3)], **GATES)
    assert len(bad) == 1 and bad[0].startswith("DCD: differs by")
    # past 1, the gate is relative to the loss's size
    assert tool.gate_failures([row()], [("big", 100.0, 100.005)], **GATES) == []
