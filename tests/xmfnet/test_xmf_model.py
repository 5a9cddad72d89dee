import pytest
import torch

from xmfnet import ops
from xmfnet.config import PRESETS, TrainConfig, XMFnetConfig, get_config
from xmfnet.image_encoder import ImageEncoder, ResNetTrunk, load_resnet18_weights
from xmfnet.nn import XMFnet
from xmfnet.point_encoder import PointEncoder


def torchvision_resnet18_shapes() -> dict[str, tuple[int, ...]]:
    """Keys and shapes of torchvision.models.resnet18().state_dict(), written out from its
    published architecture (torchvision itself is not a dependency)."""
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(prefix, c):
        for name in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{name}"] = (c,)
        shapes[f"{prefix}.num_batches_tracked"] = ()

    shapes["conv1.weight"] = (64, 3, 7, 7)
    bn("bn1", 64)
    cin = 64
    for layer, cout in zip((1, 2, 3, 4), (64, 128, 256, 512)):
        for block in (0, 1):
            p = f"layer{layer}.{block}"
            bin_ = cin if block == 0 else cout
            shapes[f"{p}.conv1.weight"] = (cout, bin_, 3, 3)
            bn(f"{p}.bn1", cout)
            shapes[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
            bn(f"{p}.bn2", cout)
            if block == 0 and layer > 1:
                shapes[f"{p}.downsample.0.weight"] = (cout, bin_, 1, 1)
                bn(f"{p}.downsample.1", cout)
        cin = cout
    shapes["fc.weight"] = (1000, 512)
    shapes["fc.bias"] = (1000,)
    return shapes


def fake_resnet18_state(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {k: (torch.tensor(7) if s == () else torch.randn(s, generator=g)) for k, s in torchvision_resnet18_shapes().items()}


@pytest.mark.parametrize("unimodal", [False, True])
@pytest.mark.parametrize("n_in", [512, 700])
def test_small_forward_shapes(unimodal, n_in):
    cfg = get_config("small", unimodal=unimodal)
    model = XMFnet(cfg)
    partial = torch.rand(2, n_in, 3)
    image = None if unimodal else torch.rand(2, 3, 224, 224)
    out = model(partial, image)
    assert out.shape == (2, cfg.output_points, 3) == (2, 512, 3)
    # The tail is FPS(partial, keep_points): exact input points, deterministic.
    expect = ops.sample_farthest_points(partial, cfg.keep_points)[0]
    torch.testing.assert_close(out[:, -cfg.keep_points :], expect)
    torch.testing.assert_close(model(partial, image), out)


@pytest.mark.parametrize("unimodal", [False, True])
def test_paper_forward_and_token_shapes(unimodal):
    cfg = get_config("paper", unimodal=unimodal)
    model = XMFnet(cfg).eval()
    partial = torch.rand(1, 2048, 3)
    image = torch.rand(1, 3, 224, 224)
    with torch.no_grad():
        out = model(partial, None if unimodal else image)
        tokens = model.point_encoder(partial)
        assert tokens.shape == (1, 128, 256)
        if not unimodal:
            assert model.image_encoder(image).shape == (1, 196, 256)
    assert out.shape == (1, 2048, 3)
    assert cfg.output_points == 2048 and cfg.image_tokens == 196
    assert (model.image_encoder is None) == unimodal


def test_multimodal_needs_image_and_enough_points():
    model = XMFnet(get_config("small"))
    with pytest.raises(ValueError):
        model(torch.rand(1, 512, 3), None)
    with pytest.raises(ValueError):
        model(torch.rand(1, 300, 3), torch.rand(1, 3, 64, 64))


@pytest.mark.parametrize("unimodal", [False, True])
def test_every_parameter_receives_gradient(unimodal):
    model = XMFnet(get_config("small", unimodal=unimodal))
    out = model(torch.rand(2, 512, 3), None if unimodal else torch.rand(2, 3, 64, 64))
    (out ** 2).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, missing


def test_point_encoder_stage_sizes():
    cfg = get_config("small")
    enc = PointEncoder(cfg)
    x = torch.rand(3, cfg.num_points, 3)
    h1 = enc.conv1(x)
    h2 = enc.conv2(h1)
    p1, idx1 = enc.pool1(h2)
    assert h1.shape == h2.shape == (3, 512, 32) and p1.shape == (3, 128, 32) and idx1.shape == (3, 128)
    assert enc(x).shape == (3, 32, 64)


def test_image_encoder_resizes_and_projects():
    cfg = get_config("small")
    enc = ImageEncoder(cfg)
    assert enc(torch.rand(2, 3, 224, 224)).shape == (2, 16, 64)
    assert enc(torch.rand(2, 3, 64, 64)).shape == (2, 16, 64)
    narrow = XMFnetConfig(image_widths=(64, 64, 128, 128))  # layer3 width != token width
    assert isinstance(ImageEncoder(narrow).proj, torch.nn.Linear)
    assert isinstance(ImageEncoder(XMFnetConfig()).proj, torch.nn.Identity)


def test_trunk_has_torchvision_keys_minus_layer4_and_fc():
    expected = {k: s for k, s in torchvision_resnet18_shapes().items() if not k.startswith(("layer4.", "fc."))}
    got = {k: tuple(v.shape) for k, v in ResNetTrunk().state_dict().items()}
    assert got == expected


def test_load_torchvision_state_dict_file(tmp_path):
    state = fake_resnet18_state()
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    model = XMFnet(get_config("paper"))
    load_resnet18_weights(model, path)
    trunk = model.image_encoder.backbone
    assert torch.equal(trunk.layer3[1].conv2.weight, state["layer3.1.conv2.weight"])
    assert torch.equal(trunk.layer2[0].downsample[1].running_var, state["layer2.0.downsample.1.running_var"])
    assert torch.equal(trunk.bn1.weight, state["bn1.weight"])

    broken = dict(state)
    del broken["layer1.0.bn2.bias"]
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(RuntimeError):
        load_resnet18_weights(trunk, tmp_path / "broken.pth")
    with pytest.raises(ValueError):
        load_resnet18_weights(XMFnet(get_config("paper", unimodal=True)), path)


def test_config_presets_round_trip_and_validation():
    assert set(PRESETS) == {"paper", "small", "paper-weak", "small-weak", "small-2048",
                            "small-2048-weak", "small-2048in", "small-2048in-weak"}
    for name in ("small-2048", "small-2048-weak", "small-2048in", "small-2048in-weak"):  # the protocol's output size
        assert get_config(name).output_points == 2048
    for name in ("small-2048in", "small-2048in-weak"):  # and its input size
        assert get_config(name).num_points == 2048
    paper = get_config()
    assert paper.num_points == 2048 and paper.edge_channels == (64, 64, 128, 256) and paper.token_dim == 256
    assert paper.edge_k == 20 and paper.pool_k == (16, 6) and paper.num_heads == 4
    assert paper.decoder_branches * paper.decoder_points == 1024 and paper.keep_points == 1024
    weak = get_config("paper-weak")
    assert weak.decoder_branches * weak.decoder_points == 2048 and weak.keep_points == 0
    assert len(weak.fusion_blocks) == 8 and weak.fusion_blocks[weak.fusion_skip_from] == "self"
    for cfg in (paper, weak, get_config("small-weak", unimodal=True), TrainConfig(mode="weak", init="reference")):
        d = cfg.to_dict()
        assert type(cfg).from_dict(d) == cfg
        assert type(cfg).from_dict({k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}) == cfg
    with pytest.raises(ValueError):
        XMFnetConfig(num_heads=3)
    with pytest.raises(ValueError):
        XMFnetConfig(encoder_points=(4096, 128))
    with pytest.raises(ValueError):
        TrainConfig(mode="semi")
    with pytest.raises(ValueError):
        XMFnetConfig.from_dict({"not_a_field": 1})
    with pytest.raises(ValueError):
        XMFnetConfig(fusion_blocks=("cross", "attend"))
    with pytest.raises(ValueError):
        XMFnetConfig(fusion_skip_from=4)  # must come before the skip block
    with pytest.raises(ValueError):
        TrainConfig(init="xavier")
    with pytest.raises(KeyError):
        get_config("huge")


def test_autocast_keeps_coordinates_in_float32():
    cfg = get_config("small")
    model = XMFnet(cfg)
    partial = torch.rand(2, 600, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(partial, torch.rand(2, 3, 64, 64))
    assert out.dtype == torch.float32
    torch.testing.assert_close(out[:, -cfg.keep_points :], ops.sample_farthest_points(partial, cfg.keep_points)[0],
                               rtol=0, atol=0)
