"""The authors' networks: parameter counts, per-layer checks against explicit loops and the
paper's equations, and the checkpoint converter against the reference's state-dict listing
(tests/data/xmfnet-*-state-dict.tsv: every key, shape and dtype of their two networks)."""

import ast
import io
import math
import pickle
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from xmfnet.checkpoints import (
    CheckpointError,
    detect_variant,
    from_reference,
    import_reference,
    load_any,
    read_checkpoint,
    reference_layout,
    to_reference,
)
from xmfnet.config import get_config
from xmfnet.nn import BranchDecoder, Fusion, XMFnet, reference_init_
from xmfnet.point_encoder import EdgeConv, EdgePool

DATA = Path(__file__).resolve().parents[1] / "data"
LISTINGS = {"supervised": ("paper", DATA / "xmfnet-supervised-state-dict.tsv"),
            "weak": ("paper-weak", DATA / "xmfnet-weakly-state-dict.tsv")}


def read_listing(path):
    """[(key, shape, dtype)] of a state-dict listing."""
    rows = [ln.rstrip("\n").split("\t") for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    assert rows[0] == ["key", "shape", "dtype"]
    return [(k, tuple(ast.literal_eval(s)), d) for k, s, d in rows[1:]]


def listing_state(path, seed=0):
    """A reference state dict with distinct random values, built from the listing alone; the
    DGCNN BatchNorms listed twice (bnK and convK.1, one module in their code) share values."""
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape, dtype in read_listing(path):
        state[key] = (torch.randint(0, 10_000, shape, generator=g) if dtype == "int64"
                      else torch.randn(shape, generator=g))
    for key in list(state):
        parts = key.split(".")
        if parts[0] == "pc_encoder" and parts[1].startswith("bn"):
            twin = f"pc_encoder.conv{parts[1][2:]}.1.{'.'.join(parts[2:])}"
            state[twin] = state[key]
    return state


def n_trainable(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# ----------------------------------------------------------------------------- structure


def test_paper_networks_have_the_reference_parameter_counts():
    sup, weak = XMFnet(get_config("paper")), XMFnet(get_config("paper-weak"))
    assert n_trainable(sup) == 10_039_130 and n_trainable(weak) == 10_962_266
    for model, fusion, decoder in ((sup, 1_318_400, 5_779_992), (weak, 2_109_440, 5_912_088)):
        assert n_trainable(model.point_encoder) == 157_954
        assert n_trainable(model.image_encoder) == 2_782_784
        assert n_trainable(model.fusion) == fusion and n_trainable(model.decoder) == decoder


@pytest.mark.parametrize("name", ["supervised", "weak"])
def test_listing_counts_match_ours(name):
    preset, path = LISTINGS[name]
    rows = read_listing(path)
    trainable = sum(math.prod(s) for k, s, d in rows if d == "float32" and "running_" not in k
                    and not k.startswith(tuple(f"pc_encoder.conv{i}.1." for i in range(1, 6))))
    assert trainable == n_trainable(XMFnet(get_config(preset)))


@pytest.mark.parametrize("preset", ["paper-weak", "small-weak"])
def test_weak_networks_output_decoder_points_only(preset):
    cfg = get_config(preset)
    assert cfg.keep_points == 0 and cfg.output_points == cfg.decoder_branches * cfg.decoder_points
    assert len(cfg.fusion_blocks) == 8
    model = XMFnet(cfg).eval()
    partial = torch.rand(2, cfg.num_points, 3) - 0.5
    with torch.no_grad():
        out = model(partial, torch.rand(2, 3, cfg.image_size, cfg.image_size))
    assert out.shape == (2, cfg.output_points, 3)
    # No copy of the input: no output point coincides with a partial point.
    assert torch.cdist(out, partial).min() > 0


# ----------------------------------------------------------------------------- layers vs loops


def randomise_bn_(bn, g):
    """Scales of both signs and non-trivial running statistics."""
    with torch.no_grad():
        sign = torch.where(torch.rand(bn.weight.shape, generator=g) < 0.4, -1.0, 1.0)
        bn.weight.copy_((0.5 + torch.rand(bn.weight.shape, generator=g)) * sign)
        bn.bias.copy_(0.3 * torch.randn(bn.bias.shape, generator=g))
        bn.running_mean.copy_(0.3 * torch.randn(bn.running_mean.shape, generator=g))
        bn.running_var.copy_(0.5 + torch.rand(bn.running_var.shape, generator=g))


def brute_knn(x, k):
    """(B, N, C) -> (B, N, k) indices of the k nearest points (self first), full distance matrix."""
    d = ((x.unsqueeze(2) - x.unsqueeze(1)) ** 2).sum(-1)
    return d.argsort(dim=-1)[..., :k]


def bn_explicit(values, bn, training):
    """values: (E, C) all the positions one BatchNorm sees; returns normalised (E, C)."""
    if training:
        mean, var = values.mean(0), values.var(0, unbiased=False)
    else:
        mean, var = bn.running_mean, bn.running_var
    return (values - mean) / torch.sqrt(var + bn.eps) * bn.weight + bn.bias


@pytest.mark.parametrize("training", [True, False])
def test_edgeconv_equals_explicit_loops_over_neighbours(training):
    g = torch.Generator().manual_seed(0)
    B, N, C, O, k = 2, 24, 5, 7, 6
    conv = EdgeConv(C, O, k).double()
    randomise_bn_(conv.bn, g)
    conv.train(training)
    x = torch.randn(B, N, C, generator=g, dtype=torch.float64)
    running_before = conv.bn.running_mean.clone(), conv.bn.running_var.clone()
    out = conv(x)

    idx = brute_knn(x, k)
    W = conv.conv.weight
    edges = torch.stack([torch.stack([torch.stack([W @ torch.cat([x[b, j] - x[b, i], x[b, i]]) for j in idx[b, i]])
                                      for i in range(N)]) for b in range(B)])  # (B, N, k, O)
    normed = bn_explicit(edges.reshape(-1, O), conv.bn, training).view(B, N, k, O)
    expect = F.leaky_relu(normed, 0.2).amax(dim=2)
    torch.testing.assert_close(out, expect)
    if training:  # running statistics move as nn.BatchNorm's do (unbiased variance)
        m = conv.bn.momentum
        flat = edges.reshape(-1, O)
        torch.testing.assert_close(conv.bn.running_mean, (1 - m) * running_before[0] + m * flat.mean(0))
        torch.testing.assert_close(conv.bn.running_var, (1 - m) * running_before[1] + m * flat.var(0, unbiased=True))
        assert conv.bn.num_batches_tracked.item() == 1
    assert (conv.bn.weight < 0).any()  # the decreasing channels were exercised


def test_edgeconv_gradients_match_the_explicit_form():
    g = torch.Generator().manual_seed(1)
    conv = EdgeConv(4, 6, 5).double()
    randomise_bn_(conv.bn, g)
    x = torch.randn(2, 16, 4, generator=g, dtype=torch.float64, requires_grad=True)
    conv(x).pow(2).sum().backward()
    ours = x.grad.clone(), conv.conv.weight.grad.clone(), conv.bn.weight.grad.clone()
    x.grad = None
    conv.zero_grad()
    idx = brute_knn(x.detach(), 5)
    nb = x.gather(1, idx.reshape(2, -1, 1).expand(-1, -1, 4)).view(2, 16, 5, 4)
    ctr = x.unsqueeze(2).expand_as(nb)
    edges = torch.cat([nb - ctr, ctr], -1) @ conv.conv.weight.t()
    normed = F.batch_norm(edges.reshape(-1, 6), None, None, conv.bn.weight, conv.bn.bias, True)
    F.leaky_relu(normed.view(2, 16, 5, 6), 0.2).amax(2).pow(2).sum().backward()
    for a, b in zip(ours, (x.grad, conv.conv.weight.grad, conv.bn.weight.grad)):
        torch.testing.assert_close(a, b)


def test_edge_pool_equals_explicit_sort():
    g = torch.Generator().manual_seed(2)
    B, N, C, k, keep = 2, 30, 4, 5, 11
    torch.manual_seed(0)  # the scorer's initial weights: not left to the tests that ran before
    pool = EdgePool(C, k, keep).double()
    with torch.no_grad():
        pool.score.bias.fill_(-0.2)  # over half the scores clipped to 0 by the ReLU
    x = torch.randn(B, N, C, generator=g, dtype=torch.float64)
    pooled, kept = pool(x)
    idx = brute_knn(x, k)
    w, b = pool.score.weight[0].detach(), pool.score.bias[0].detach()
    clipped = positive = 0
    for bi in range(B):
        scores = [max(0.0, max(float(w @ torch.cat([x[bi, j] - x[bi, i], x[bi, i]]) + b) for j in idx[bi, i]))
                  for i in range(N)]
        order = sorted(range(N), key=lambda i: -scores[i])[:keep]
        assert scores[order[-1]] > 0  # no tie at 0 among the kept points: the order is defined
        assert kept[bi].tolist() == order
        expect = torch.stack([x[bi, i] * math.tanh(scores[i]) for i in order])
        torch.testing.assert_close(pooled[bi], expect)
        clipped += sum(s == 0.0 for s in scores)
        positive += sum(s > 0 for s in scores)
    assert clipped > 0 and positive > 0


@pytest.mark.parametrize("training", [True, False])
def test_one_decoder_branch_equals_the_equation(training):
    """Branch k: Z = MLP(X) with BN + ReLU after every layer; A = softmax_T(W3 r(BN(W2 r(BN(W1 Z))))),
    Y = W4 (A Z) + b4; the branch's slice of the output equals it."""
    cfg = get_config("small")
    g = torch.Generator().manual_seed(3)
    dec = BranchDecoder(cfg.token_dim, cfg).double()
    for bn in (*dec.mapping_bn, *dec.attention_bn):
        with torch.no_grad():
            bn.weight.copy_(torch.randn(bn.weight.shape, generator=g, dtype=torch.float64))
            bn.bias.copy_(torch.randn(bn.bias.shape, generator=g, dtype=torch.float64))
            bn.running_mean.copy_(0.2 * torch.randn(bn.running_mean.shape, generator=g, dtype=torch.float64))
            bn.running_var.copy_(0.5 + torch.rand(bn.running_var.shape, generator=g, dtype=torch.float64))
    dec.train(training)
    B, T = 3, 10
    x = torch.randn(B, T, cfg.token_dim, generator=g, dtype=torch.float64)
    state = {k: v.clone() for k, v in dec.state_dict().items()}
    out = dec(x)
    M = cfg.decoder_points

    def bn(values, prefix, k):  # values (B, T, C): one BatchNorm1d over (B, C, T)
        flat = values.reshape(-1, values.shape[-1])
        if training:
            mean, var = flat.mean(0), flat.var(0, unbiased=False)
        else:
            mean, var = state[f"{prefix}.running_mean"][k], state[f"{prefix}.running_var"][k]
        return ((flat - mean) / torch.sqrt(var + 1e-5) * state[f"{prefix}.weight"][k] + state[f"{prefix}.bias"][k]).view_as(values)

    for k in range(cfg.decoder_branches):
        z = x
        for j in range(len(dec.mapping)):
            z = F.relu(bn(z @ state[f"mapping.{j}.weight"][k].t() + state[f"mapping.{j}.bias"][k], f"mapping_bn.{j}", k))
        a = z
        for j in range(len(dec.attention)):
            a = a @ state[f"attention.{j}.weight"][k].t() + state[f"attention.{j}.bias"][k]
            if j < len(dec.attention_bn):
                a = F.relu(bn(a, f"attention_bn.{j}", k))
        weights = a.transpose(1, 2).softmax(dim=-1)  # (B, M, T): each point attends over the tokens
        y = (weights @ z) @ state["out.weight"][k].t() + state["out.bias"][k]
        torch.testing.assert_close(out[:, k * M:(k + 1) * M], y)


@pytest.mark.parametrize("preset", ["paper", "paper-weak"])
def test_fusion_runs_the_blocks_in_the_reference_order(preset):
    cfg = get_config("small").replace(fusion_blocks=get_config(preset).fusion_blocks,
                                      fusion_skip_from=get_config(preset).fusion_skip_from)
    fusion = Fusion(cfg).eval()
    g = torch.Generator().manual_seed(4)
    pts, img = torch.randn(2, 8, cfg.token_dim, generator=g), torch.randn(2, 5, cfg.token_dim, generator=g)
    b = fusion.blocks
    if preset == "paper":  # cross, self (saved), cross, self, skip
        x = b[1](*(2 * [b[0](pts, img)]))
        expect = b[4](b[3](*(2 * [b[2](x, img)])), x)
    else:  # self, cross, self (saved), cross, self, skip, cross, self
        x = b[2](*(2 * [b[1](b[0](pts, pts), img)]))
        y = b[5](b[4](*(2 * [b[3](x, img)])), x)
        expect = b[7](*(2 * [b[6](y, img)]))
    with torch.no_grad():
        torch.testing.assert_close(fusion(pts, img), expect)


def test_reference_init_follows_the_authors_script():
    torch.manual_seed(0)
    model = reference_init_(XMFnet(get_config("paper")))
    convs = torch.cat([model.point_encoder.conv2.conv.weight.flatten(), model.image_encoder.backbone.layer3[0].conv1.weight.flatten(),
                       model.decoder.attention[1].weight.flatten()])
    assert abs(convs.std().item() - 0.02) < 1e-3 and abs(convs.mean().item()) < 1e-3
    bns = torch.cat([model.point_encoder.conv1.bn.weight, model.decoder.mapping_bn[0].weight.flatten()])
    assert abs(bns.mean().item() - 1) < 5e-3 and abs(bns.std().item() - 0.02) < 5e-3
    assert torch.all(model.decoder.mapping_bn[0].bias == 0)
    # Linear layers keep PyTorch's default U(-1/sqrt(in), 1/sqrt(in)): their script leaves them alone.
    fc = model.decoder.mapping[1].weight
    assert fc.abs().max() <= 1 / math.sqrt(512) and fc.std() > 0.5 / math.sqrt(3 * 512)


# ----------------------------------------------------------------------------- checkpoints


@pytest.mark.parametrize("name", ["supervised", "weak"])
def test_listing_imports_strictly_and_exports_back_byte_for_byte(name):
    preset, path = LISTINGS[name]
    ref = listing_state(path)
    assert detect_variant(ref) == name
    cfg = get_config(preset)
    model = XMFnet(cfg)
    model.load_state_dict(from_reference(ref, cfg), strict=True)
    back = to_reference(model.state_dict(), cfg)
    assert list(back) == [k for k, _, _ in read_listing(path)]  # their keys, in their order
    for key, value in ref.items():
        assert back[key].dtype == value.dtype and back[key].shape == value.shape
        assert torch.equal(back[key], value), key
    # A decoder branch lands in its own slice of the stacked weights.
    torch.testing.assert_close(model.decoder.mapping[0].weight[5], ref["decoder.featmap.5.fc1.weight"], rtol=0, atol=0)
    torch.testing.assert_close(model.decoder.attention[2].weight[3], ref["decoder.pointgen.3.conv3.weight"][..., 0],
                               rtol=0, atol=0)
    assert model.point_encoder.conv2.bn.num_batches_tracked == ref["pc_encoder.bn2.num_batches_tracked"]


def test_layout_covers_every_entry_once_per_branch():
    cfg = get_config("paper")
    layout = reference_layout(cfg)
    assert len({e.ref_key for e in layout}) == len(layout)
    ours = XMFnet(cfg).state_dict()
    places = {(e.ours, e.branch) for e in layout}
    for key, value in ours.items():
        branches = {b for k, b in places if k == key}
        assert branches == ({None} if not key.startswith("decoder.") else set(range(cfg.decoder_branches))), key


def _save(obj, path):
    torch.save(obj, path)
    return path


def test_reference_files_of_every_wrapping_load(tmp_path):
    ref = listing_state(LISTINGS["supervised"][1])
    expect = from_reference(ref, get_config("paper"))
    files = {
        "dict": {"epoch": 160, "model_state_dict": ref, "optimizer_state_dict": {}, "loss": torch.tensor(0.1)},
        "bare": ref,
        "dataparallel": {"model_state_dict": {f"module.{k}": v for k, v in ref.items()}},
    }
    for name, obj in files.items():
        config, state, info = import_reference(_save(obj, tmp_path / f"{name}.pth"))
        assert config == get_config("paper") and info["variant"] == "supervised"
        assert all(torch.equal(state[k], expect[k]) for k in expect), name
    assert import_reference(tmp_path / "dict.pth")[2]["epoch"] == 160
    config, _, info = load_any(tmp_path / "bare.pth")
    assert info["source"] == "reference"


def test_a_file_that_does_not_fit_names_the_first_bad_key(tmp_path):
    cfg = get_config("paper")
    ref = listing_state(LISTINGS["supervised"][1])
    missing = {k: v for k, v in ref.items() if k != "decoder.pointgen.2.conv1.bias"}
    with pytest.raises(CheckpointError, match=r"decoder\.pointgen\.2\.conv1\.bias: missing"):
        from_reference(missing, cfg)
    with pytest.raises(CheckpointError, match=r"extra\.weight: unexpected"):
        from_reference({**ref, "extra.weight": torch.zeros(1)}, cfg)
    wrong = dict(ref, **{"cross_attn2.in_proj_weight": torch.zeros(768, 128)})
    with pytest.raises(CheckpointError, match=r"cross_attn2\.in_proj_weight: shape \(768, 128\).*\(768, 256\)"):
        from_reference(wrong, cfg)
    twins = dict(ref, **{"pc_encoder.conv3.1.running_mean": ref["pc_encoder.bn3.running_mean"] + 1})
    with pytest.raises(CheckpointError, match=r"pc_encoder\.conv3\.1\.running_mean: differs from pc_encoder\.bn3"):
        from_reference(twins, cfg)
    # A weak file forced to the supervised variant fails on its first extra block.
    weak = _save({"model_state_dict": listing_state(LISTINGS["weak"][1])}, tmp_path / "weak.pth")
    with pytest.raises(CheckpointError, match=r"weak\.pth: self_attn0\..*unexpected"):
        import_reference(weak, "supervised")


class _Boom:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_malicious_or_corrupt_files_are_refused_with_the_path(tmp_path, capsys):
    evil = tmp_path / "evil.pth"
    torch.save({"model_state_dict": {"w": torch.zeros(1)}, "payload": _Boom()}, evil)
    with pytest.raises(CheckpointError, match=r"evil\.pth: refused to unpickle"):
        read_checkpoint(evil)
    assert "must never run" not in capsys.readouterr().out
    raw = tmp_path / "raw.pkl"
    raw.write_bytes(pickle.dumps({"a": 1}))
    truncated = tmp_path / "truncated.pth"
    buf = io.BytesIO()
    torch.save({"model_state_dict": {"w": torch.zeros(100)}}, buf)
    truncated.write_bytes(buf.getvalue()[:200])
    for path in (raw, truncated):
        with pytest.raises(CheckpointError, match=path.name):
            read_checkpoint(path)


def test_export_of_a_network_without_reference_counterpart_is_refused():
    cfg = get_config("small", image_widths=(16, 16, 32, 48))  # needs a token projection theirs lacks
    with pytest.raises(CheckpointError, match="image_encoder.proj.weight: .*no counterpart"):
        to_reference(XMFnet(cfg).state_dict(), cfg)
