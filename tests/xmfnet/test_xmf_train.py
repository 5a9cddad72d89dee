import json
import math
import re
import time

import cv2
import numpy as np
import pytest
import torch
from xmf_helpers import assert_same_epoch_means, simple_mixup, simple_resample

from xmfnet import LoopSpec, ModelSpec, RecipeSpec, RunSpec, TrainConfig, Trainer, get_config, run_training
from xmfnet.synthetic import make_batch

SMALL = get_config("small")
# The weak network: all 512 output points come from the decoder, so the rendering term has
# something to move.
SMALL_WEAK = get_config("small-weak")


def weak_config(**kw):
    base = dict(mode="weak", render_radius=0.08, render_lambda=1.0, epochs=1000)
    base.update(kw)
    return TrainConfig(**base)


def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def test_lr_schedule_reaches_the_optimizer():
    batch = make_batch(2)
    tr = Trainer(SMALL, TrainConfig(milestones=(1, 2), epochs=3), progress=False)
    assert tr.scheduler.optimizer is tr.optimizer
    seen = [tr.lr]
    for epoch in (1, 2, 3):
        tr.fit([batch], epochs=epoch)
        seen.append(tr.optimizer.param_groups[0]["lr"])
    assert seen == pytest.approx([1e-3, 1e-4, 1e-5, 1e-5])  # two milestones, two decays
    assert tr.step == 3 and tr.epoch == 3


def test_supervised_run_overfits_and_writes_outputs(tmp_path):
    batch = make_batch(4, seed=3)
    tr = Trainer(SMALL, TrainConfig(epochs=1), tmp_path, progress=False)
    tr.fit([batch] * 80, val_data=[batch])
    steps = [r for r in read_jsonl(tmp_path / "metrics.jsonl") if r["kind"] == "step"]
    assert [r["step"] for r in steps] == list(range(1, 81)) and {r["epoch"] for r in steps} == {1}
    assert all(r["phase"] == "supervised" and r["samples_per_s"] > 0 and "lr" in r for r in steps)
    first, last = steps[0]["cd_l1"], np.mean([r["cd_l1"] for r in steps[-3:]])
    assert last < 0.5 * first
    epochs = [r for r in read_jsonl(tmp_path / "metrics.jsonl") if r["kind"] == "epoch"]
    assert len(epochs) == 1 and epochs[0]["epoch"] == 1
    assert epochs[0]["val_cd"] > 0 and 0 <= epochs[0]["val_fscore"] <= 1
    png = cv2.imread(str(tmp_path / "curves.png"))
    assert png is not None and png.shape == (480, 1920, 3) and png.std() > 0
    assert (tmp_path / "checkpoints" / "last.pt").exists()
    assert (tmp_path / "checkpoints" / "epoch_0001.pt").exists()
    assert not list((tmp_path / "checkpoints").glob(".*tmp*"))


def test_weak_run_alternates_and_rendering_loss_falls():
    batch = make_batch(4, seed=0)
    batch["gt"] = torch.full_like(batch["gt"], float("nan"))  # weak mode must never read it
    tr = Trainer(SMALL_WEAK, weak_config(), resample=simple_resample, mixup=simple_mixup, progress=False)
    logs = [tr.train_step(batch) for _ in range(60)]
    assert all("wcd" in r for r in logs[0::2]) and all("dcd" in r and "render" in r for r in logs[1::2])
    assert all(math.isfinite(r["loss"]) for r in logs)
    render = [r["render"] for r in logs[1::2]]
    # lambda = 1 gives ratios of 0.37-0.53 over seeds; without the rendering term (lambda = 0) the
    # Chamfer terms alone reach only 0.75-0.78, so this bound needs the rendering gradient.
    assert np.mean(render[-4:]) < 0.65 * np.mean(render[:4])


def test_rendering_term_contributes_gradients():
    """Same state, batch and RNG: an image step with lambda > 0 moves the weights differently."""
    batch = make_batch(4, seed=1)
    grads = []
    for lam in (0.0, 1.0):
        tr = Trainer(SMALL_WEAK, weak_config(render_lambda=lam), resample=simple_resample, mixup=simple_mixup,
                     progress=False)
        tr.step = 1  # odd step: the L_I phase
        loss, logs = tr.objectives.image(batch)
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in tr.model.parameters() if p.grad is not None]))
        assert logs["render"] > 0
    assert not torch.allclose(grads[0], grads[1])


def test_render_size_rescales_camera_and_silhouette(monkeypatch):
    import xmfnet.objectives as objectives_module
    from vipcdata.cameras import scale_intrinsics

    seen = {}
    real_render, real_loss = objectives_module.render_silhouette, objectives_module.rendering_loss

    def spy_render(points, K, R, t, size, radius, **kw):
        seen.update(K=K, size=size, n=points.shape[0])
        return real_render(points, K, R, t, size, radius, **kw)

    def spy_loss(rendered, sil, *args):
        seen.update(rendered=rendered.shape, sil=sil)
        return real_loss(rendered, sil, *args)

    monkeypatch.setattr(objectives_module, "render_silhouette", spy_render)
    monkeypatch.setattr(objectives_module, "rendering_loss", spy_loss)
    batch = make_batch(4, seed=2, image_size=64)
    tr = Trainer(SMALL_WEAK, weak_config(render_size=32), resample=simple_resample, mixup=simple_mixup,
                 progress=False)
    tr.step = 1
    _, logs = tr.objectives.image(batch)
    assert seen["n"] == 2 and seen["size"] == (32, 32) and seen["rendered"] == (2, 32, 32)
    torch.testing.assert_close(seen["K"], scale_intrinsics(batch["K"][2:], 0.5))
    expect = (torch.nn.functional.avg_pool2d(batch["silhouette"][2:], 2) >= 0.5).float()
    torch.testing.assert_close(seen["sil"], expect)
    assert 0 < logs["render"] < 1


def test_rendering_term_uses_the_original_half_and_its_camera(monkeypatch):
    """The first half of an image-step batch is mixed, the second holds the original partials:
    only the second half's predictions, silhouettes and cameras (K, R, t of the image's view,
    as the loaders deliver them) may reach the rendering loss; NaN in the first half's
    silhouettes and cameras would make it NaN."""
    import xmfnet.objectives as objectives_module

    seen = {}
    real_render, real_dcd = objectives_module.render_silhouette, objectives_module.density_aware_chamfer

    def spy_render(points, K, R, t, size, radius, **kw):
        seen.update(points=points.detach().clone(), K=K, R=R, t=t)
        return real_render(points, K, R, t, size, radius, **kw)

    def spy_dcd(pred, target, *args):
        seen.update(pred=pred.detach().clone())
        return real_dcd(pred, target, *args)

    monkeypatch.setattr(objectives_module, "render_silhouette", spy_render)
    monkeypatch.setattr(objectives_module, "density_aware_chamfer", spy_dcd)
    batch = make_batch(4, seed=4, image_size=64)
    for key in ("silhouette", "K", "R", "t"):
        batch[key] = batch[key].clone()
        batch[key][:2] = float("nan")
    tr = Trainer(SMALL_WEAK, weak_config(resample_in_image_step=False), resample=simple_resample,
                 mixup=simple_mixup, progress=False)
    tr.step = 1
    _, logs = tr.objectives.image(batch)
    assert math.isfinite(logs["render"]) and logs["render"] > 0
    for key in ("K", "R", "t"):
        assert torch.equal(seen[key], batch[key][2:])
    # The rendered points are the prediction's second half (the originals), the whole prediction
    # goes to the DCD term.
    assert torch.equal(seen["points"], seen["pred"][2:])


def test_a_stop_at_an_epochs_last_step_records_the_epoch_first(tmp_path):
    """max_steps on an epoch's last batch: the epoch's record (means, validation) and its
    checkpoint come first, so the resumed run starts the next epoch."""
    data = [make_batch(2, seed=s, image_size=64) for s in range(3)]
    val = [make_batch(2, seed=9, image_size=64)]
    cfg = TrainConfig(epochs=2, seed=3)
    straight = Trainer(SMALL, cfg, tmp_path / "a", progress=False)
    straight.fit(data, val_data=val)
    first = Trainer(SMALL, cfg, tmp_path / "b", progress=False)
    first.fit(data, max_steps=3, val_data=val)
    assert (first.epoch, first.step, first.batch_in_epoch) == (1, 3, 0)
    assert torch.load(tmp_path / "b" / "checkpoints" / "last.pt", weights_only=True)["epoch"] == 1
    assert first.fit(data, max_steps=3, val_data=val) == {}  # nothing left to do below max_steps
    resumed = Trainer.from_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt", tmp_path / "b", progress=False)
    resumed.fit(data, val_data=val)
    recs = read_jsonl(tmp_path / "b" / "metrics.jsonl")
    assert [r["epoch"] for r in recs if r["kind"] == "epoch"] == [1, 2]
    assert_same_epoch_means(read_jsonl(tmp_path / "a" / "metrics.jsonl"), recs)


def test_val_every_validates_on_its_epochs_and_the_last_and_changes_no_step(tmp_path):
    """Validation every 2 of 5 epochs: epochs 2, 4 and 5 carry val metrics, and the training steps
    are those of a run that validates every epoch (validation draws no training randomness)."""
    data = [make_batch(2, seed=s, image_size=64) for s in range(2)]
    val = [make_batch(2, seed=9, image_size=64)]
    cfg = TrainConfig(epochs=5, seed=3)
    runs = {}
    for every in (1, 2):
        Trainer(SMALL, cfg, tmp_path / str(every), progress=False).fit(data, val_data=val, val_every=every)
        runs[every] = read_jsonl(tmp_path / str(every) / "metrics.jsonl")
    validated = {every: [r["epoch"] for r in recs if r["kind"] == "epoch" and "val_cd" in r]
                 for every, recs in runs.items()}
    assert validated == {1: [1, 2, 3, 4, 5], 2: [2, 4, 5]}
    losses = {every: [r["loss"] for r in recs if r["kind"] == "step"] for every, recs in runs.items()}
    assert len(losses[1]) == 10 and losses[1] == losses[2]


def test_epoch_means_and_seconds_survive_a_mid_epoch_stop(tmp_path):
    """An epoch split by a stop reports the means of all its steps and the time of both parts."""
    data = [make_batch(2, seed=s, image_size=64) for s in range(3)]
    cfg = TrainConfig(epochs=1, seed=3)
    straight = Trainer(SMALL, cfg, tmp_path / "a", progress=False)
    straight.fit(data)
    first = Trainer(SMALL, cfg, tmp_path / "b", progress=False)
    t0 = time.perf_counter()
    first.fit(data, max_steps=2)
    first_seconds = time.perf_counter() - t0
    assert (first.epoch, first.batch_in_epoch) == (0, 2)
    resumed = Trainer.from_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt", tmp_path / "b", progress=False)
    t0 = time.perf_counter()
    resumed.fit(data)
    resumed_seconds = time.perf_counter() - t0
    recs = read_jsonl(tmp_path / "b" / "metrics.jsonl")
    assert_same_epoch_means(read_jsonl(tmp_path / "a" / "metrics.jsonl"), recs)
    epoch1 = next(r for r in recs if r["kind"] == "epoch")
    steps = [r["loss"] for r in recs if r["kind"] == "step"]
    assert len(steps) == 3 and epoch1["loss"] == pytest.approx(sum(steps) / 3)
    assert epoch1["epoch_time_s"] > 0.5 * first_seconds + 0.5 * resumed_seconds


def _params(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_resume_reproduces_uninterrupted_run(tmp_path):
    data = [make_batch(2, seed=s, image_size=64) for s in range(3)]
    cfg = weak_config(render_size=32, milestones=(1,), epochs=2, seed=7)
    kw = dict(resample=simple_resample, mixup=simple_mixup, progress=False)

    straight = Trainer(SMALL, cfg, tmp_path / "a", **kw)
    straight.fit(data)
    assert straight.step == 6
    # epoch means average each term over the steps that have it (L_PC on steps 1, 3; L_I on 2)
    recs = read_jsonl(tmp_path / "a" / "metrics.jsonl")
    steps = {r["step"]: r for r in recs if r["kind"] == "step"}
    epoch1 = next(r for r in recs if r["kind"] == "epoch" and r["epoch"] == 1)
    assert epoch1["wcd"] == pytest.approx((steps[1]["wcd"] + steps[3]["wcd"]) / 2)
    assert epoch1["dcd"] == pytest.approx(steps[2]["dcd"]) and epoch1["render"] == pytest.approx(steps[2]["render"])

    first = Trainer(SMALL, cfg, tmp_path / "b", **kw)
    first.fit(data, max_steps=4)  # stops mid-epoch 2, after the LR milestone
    assert (first.epoch, first.step, first.batch_in_epoch) == (1, 4, 1)
    ckpt_path = tmp_path / "b" / "checkpoints" / "last.pt"
    ckpt = torch.load(ckpt_path, weights_only=True)
    assert ckpt["model_config"] == SMALL.to_dict() and ckpt["train_config"]["mode"] == "weak"
    assert isinstance(ckpt["rng"]["augment"][0], torch.Tensor)
    del first

    resumed = Trainer.from_checkpoint(ckpt_path, tmp_path / "b", **kw)
    assert resumed.lr == pytest.approx(1e-4)
    resumed.fit(data)
    assert resumed.step == 6
    a, b = _params(straight.model), _params(resumed.model)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # the resumed log continues where the checkpoint left off, without duplicates
    resumed_recs = read_jsonl(tmp_path / "b" / "metrics.jsonl")
    steps = [r["step"] for r in resumed_recs if r["kind"] == "step"]
    assert steps == list(range(1, 7))
    # and epoch 2, split by the resume, averages all three of its steps as the straight run's does
    assert_same_epoch_means(recs, resumed_recs)
    # sanity: the weights did move during the last two steps
    assert any(not torch.equal(a[k], ckpt["model"][k]) for k in a)


def test_load_rejects_a_different_architecture(tmp_path):
    tr = Trainer(SMALL, TrainConfig(), progress=False)
    path = tr.save_checkpoint(tmp_path / "c.pt")
    other = Trainer(get_config("small", unimodal=True), TrainConfig(), progress=False)
    with pytest.raises(ValueError):
        other.load_checkpoint(path)


def test_resume_accepts_a_checkpoint_from_before_a_config_field_existed(tmp_path):
    tr = Trainer(SMALL, TrainConfig(), progress=False)
    path = tr.save_checkpoint(tmp_path / "c.pt")
    ckpt = torch.load(path, weights_only=True)
    del ckpt["train_config"]["dcd_count_eps"], ckpt["model_config"]["image_normalize"]  # "older" files
    torch.save(ckpt, path)
    assert Trainer(SMALL, TrainConfig(), progress=False).load_checkpoint(path) == []
    # a field the checkpoint lacks still differs from a non-default value now
    with pytest.raises(ValueError, match="dcd_count_eps: None -> 0.5|dcd_count_eps: 0.0 -> 0.5"):
        Trainer(SMALL, TrainConfig(dcd_count_eps=0.5), progress=False).load_checkpoint(path)


def test_a_checkpoint_with_the_former_weak_mode_spelling_resumes(tmp_path):
    """Configs written before the weak mode's rename ("weakly") read as "weak": no mismatch."""
    from xmfnet.config import canonical_mode

    tr = Trainer(SMALL_WEAK, weak_config(), resample=simple_resample, mixup=simple_mixup, progress=False)
    path = tr.save_checkpoint(tmp_path / "c.pt")
    ckpt = torch.load(path, weights_only=True)
    ckpt["train_config"]["mode"] = "weakly"
    torch.save(ckpt, path)
    assert TrainConfig.from_dict(ckpt["train_config"]) == weak_config()
    assert canonical_mode("weakly") == "weak" and canonical_mode("supervised") == "supervised"
    again = Trainer(SMALL_WEAK, weak_config(), resample=simple_resample, mixup=simple_mixup, progress=False)
    assert again.load_checkpoint(path) == []
    assert Trainer.from_checkpoint(path, resample=simple_resample, mixup=simple_mixup,
                                   progress=False).config.mode == "weak"


def test_run_training_resumes_from_last(tmp_path):
    data = [make_batch(2, seed=s) for s in range(2)]
    spec = RunSpec(model=ModelSpec(config=SMALL), recipe=RecipeSpec(options={"epochs": 1}),
                   loop=LoopSpec(out=tmp_path, progress=False))
    tr = run_training(spec, data).trainer
    assert (tr.epoch, tr.step) == (1, 2)
    tr = run_training(RunSpec(model=spec.model, recipe=RecipeSpec(options={"epochs": 2}), loop=spec.loop), data).trainer
    assert (tr.epoch, tr.step) == (2, 4)
    epochs = [r["epoch"] for r in read_jsonl(tmp_path / "metrics.jsonl") if r["kind"] == "epoch"]
    assert epochs == [1, 2]


def test_unimodal_training_step_without_images():
    batch = make_batch(2)
    del batch["image"]
    tr = Trainer(get_config("small", unimodal=True), TrainConfig(), progress=False)
    assert math.isfinite(tr.train_step(batch)["loss"])


def test_amp_auto_is_off_on_cpu():
    assert Trainer(SMALL, TrainConfig(), progress=False).amp_dtype is None  # "auto"
    assert not Trainer(SMALL, TrainConfig(amp="bf16"), progress=False).scaler.is_enabled()
    with pytest.raises(ValueError, match="amp must be one of"):
        TrainConfig(amp="fp8")


def test_amp_auto_is_bf16_only_where_cuda_has_it_natively():
    from xmfnet.train import amp_dtype

    cuda = torch.device("cuda", 0)
    assert amp_dtype("auto", cuda, capability=(8, 0)) == torch.bfloat16  # A100
    assert amp_dtype("auto", cuda, capability=(9, 0)) == torch.bfloat16  # H100
    assert amp_dtype("auto", cuda, capability=(7, 0)) is None  # V100: bf16 emulated
    assert amp_dtype("auto", cuda, capability=(7, 5)) is None  # T4
    assert amp_dtype("bf16", cuda, capability=(7, 0)) == torch.bfloat16  # asked for: given
    assert amp_dtype("fp16", cuda, capability=(7, 0)) == torch.float16


@pytest.mark.parametrize("mode,amp", [("supervised", "bf16"), ("weak", "bf16"),
                                      ("supervised", "fp16")])
def test_mixed_precision_training(mode, amp, tmp_path):
    # The autocast path CUDA runs (here under CPU autocast), with loss scaling for fp16.
    batch = make_batch(4, seed=3)
    kw = dict(resample=simple_resample, mixup=simple_mixup) if mode == "weak" else {}
    cfg = weak_config(epochs=1, amp=amp) if mode == "weak" else TrainConfig(epochs=1, amp=amp)
    tr = Trainer(SMALL_WEAK if mode == "weak" else SMALL, cfg, tmp_path, progress=False, **kw)
    half = torch.bfloat16 if amp == "bf16" else torch.float16
    assert tr.amp_dtype == half and tr.scaler.is_enabled() == (amp == "fp16")
    dtypes = []
    linear = tr.model.point_encoder.head.conv
    linear.register_forward_hook(lambda m, i, o: dtypes.append(o.dtype))
    assert tr._predict(batch["partial"], batch["image"]).dtype == torch.float32
    assert dtypes == [half]  # autocast was on inside the model
    logs = [tr.train_step(batch) for _ in range(24)]
    assert all(math.isfinite(r["loss"]) for r in logs)
    assert all(torch.isfinite(p).all() for p in tr.model.parameters())
    key = "cd_l1" if mode == "supervised" else "wcd"
    values = [r[key] for r in logs if key in r]
    assert np.mean(values[-3:]) < 0.8 * np.mean(values[:3])
    if amp == "fp16":  # the scaler's state goes into the checkpoint and comes back
        tr.scaler.update(new_scale=1234.0)  # not the initial 65536
        tr.save_checkpoint(tmp_path / "amp.pt")
        back = Trainer.from_checkpoint(tmp_path / "amp.pt", tmp_path / "b", progress=False)
        assert back.scaler.is_enabled() and back.scaler.get_scale() == 1234.0


def test_doubled_weak_batches_put_the_mixed_batch_before_the_originals(monkeypatch):
    """weak_batch="doubled" (the authors' code): both phases run on [mixed batch; original batch],
    2B samples; the rendering term sees the B originals' predictions with their own cameras."""
    import xmfnet.objectives as objectives_module

    seen = {}
    real_render, real_predict = objectives_module.render_silhouette, Trainer._predict

    def spy_render(points, K, R, t, size, radius, **kw):
        seen.update(render_points=points.detach().clone(), K=K)
        return real_render(points, K, R, t, size, radius, **kw)

    def spy_predict(self, partial, image):
        seen.update(inputs=partial.clone(), images=image.clone())
        out = real_predict(self, partial, image)
        seen.update(pred=out.detach().clone())
        return out

    monkeypatch.setattr(objectives_module, "render_silhouette", spy_render)
    monkeypatch.setattr(Trainer, "_predict", spy_predict)
    batch = make_batch(4, seed=6, image_size=64)
    tr = Trainer(SMALL_WEAK, weak_config(weak_batch="doubled", resample_in_image_step=False),
                 resample=simple_resample, mixup=simple_mixup, progress=False)
    for step in (0, 1):  # L_PC, then L_I
        tr.step = step
        (tr.objectives.point_cloud if step == 0 else tr.objectives.image)(batch)
        assert seen["inputs"].shape[0] == 8
        assert torch.equal(seen["images"][4:], batch["image"])  # the originals, after the mixed batch
    assert torch.equal(seen["inputs"][4:], batch["partial"])  # L_I without resampling: the partials themselves
    assert not torch.equal(seen["inputs"][:4], batch["partial"])
    assert torch.equal(seen["render_points"], seen["pred"][4:]) and torch.equal(seen["K"], batch["K"])


def test_curves_put_validation_cd_and_fscore_on_separate_axes(tmp_path):
    from xmfnet.plot import plot_training_curves

    records = [{"kind": "step", "epoch": 1, "step": s, "cd_l1": 1.0 / s, "loss": 1.0 / s} for s in range(1, 5)]
    records += [{"kind": "epoch", "epoch": e, "step": 2 * e, "cd_l1": 1.0 / e, "val_cd": 20.0 / e,
                 "val_fscore": 0.1 * e, "val_pairs": 384} for e in (1, 2, 3)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    png = cv2.imread(str(plot_training_curves(tmp_path / "metrics.jsonl", tmp_path / "c.png")))
    assert png.shape == (480, 1920, 3)
    panels = [png[80:, i * 480:(i + 1) * 480].astype(int) for i in range(4)]  # below titles and legends
    drawn = [(p.max(-1) - p.min(-1)) > 60 for p in panels]  # coloured, not black / white / grey
    assert all(d.sum() > 20 for d in drawn)  # every panel, the F-score's included, has its line
    # On its own axis the F-score rises across the panel's height (it would be flat beside CD ~ 20).
    rows = np.nonzero(drawn[3])[0]
    assert rows.max() - rows.min() > 200


def test_weak_ablation_switches_change_the_losses(monkeypatch):
    """weak_steps="pc" never takes an image step (no renderer call); image_distance="wcd" takes the
    image step with the weighted Chamfer instead of DCD."""
    import xmfnet.objectives as objectives_mod

    batch = make_batch(4, seed=2)
    renders = []
    real_render = objectives_mod.render_silhouette
    monkeypatch.setattr(objectives_mod, "render_silhouette", lambda *a, **k: renders.append(1) or real_render(*a, **k))
    calls = {"dcd": 0}
    real_dcd = objectives_mod.density_aware_chamfer
    monkeypatch.setattr(objectives_mod, "density_aware_chamfer",
                        lambda *a, **k: calls.__setitem__("dcd", calls["dcd"] + 1) or real_dcd(*a, **k))

    pc_only = Trainer(SMALL_WEAK, weak_config(weak_steps="pc"), resample=simple_resample, mixup=simple_mixup,
                      progress=False)
    logs = [pc_only.train_step(batch) for _ in range(4)]
    assert all(set(r) == {"wcd", "loss"} for r in logs) and not renders and calls["dcd"] == 0

    no_dcd = Trainer(SMALL_WEAK, weak_config(image_distance="wcd"), resample=simple_resample, mixup=simple_mixup,
                     progress=False)
    logs = [no_dcd.train_step(batch) for _ in range(4)]
    assert all("image_wcd" in r and "render" in r for r in logs[1::2]) and len(renders) == 2
    assert calls["dcd"] == 0
    with pytest.raises(ValueError, match="weak_steps"):
        TrainConfig(weak_steps="image")
    with pytest.raises(ValueError, match="image_distance"):
        TrainConfig(image_distance="emd")


def test_supervised_dcd_term_is_added_to_the_chamfer(monkeypatch):
    from xmfnet.losses import chamfer_l1, density_aware_chamfer

    batch = make_batch(4, seed=5)
    seen = []
    real_predict = Trainer._predict
    monkeypatch.setattr(Trainer, "_predict", lambda self, *a: seen.append(real_predict(self, *a)) or seen[-1])
    plain = Trainer(SMALL, TrainConfig(epochs=1), progress=False).train_step(batch)
    assert set(plain) == {"cd_l1", "loss"} and plain["loss"] == pytest.approx(plain["cd_l1"])
    log = Trainer(SMALL, TrainConfig(epochs=1, supervised_dcd=2.0, dcd_alpha=40.0), progress=False).train_step(batch)
    pred, gt = seen[-1].detach(), batch["gt"]
    assert log["cd_l1"] == pytest.approx(chamfer_l1(pred, gt).item(), rel=1e-5)
    assert log["dcd"] == pytest.approx(density_aware_chamfer(pred, gt, alpha=40.0).item(), rel=1e-5)
    assert log["loss"] == pytest.approx(log["cd_l1"] + 2.0 * log["dcd"], rel=1e-5)
    assert log["dcd"] > 0.1  # not a vanishing term on an untrained network
    for bad in (dict(supervised_dcd=-1.0), dict(mode="weak", supervised_dcd=1.0)):
        with pytest.raises(ValueError, match="supervised_dcd"):
            TrainConfig(**bad)


def test_supervised_soft_fscore_term_is_added_to_the_loss(monkeypatch):
    from xmfnet.losses import chamfer_l1, density_aware_chamfer, soft_fscore_loss

    batch = make_batch(4, seed=6)
    seen = []
    real_predict = Trainer._predict
    monkeypatch.setattr(Trainer, "_predict", lambda self, *a: seen.append(real_predict(self, *a)) or seen[-1])
    cfg = TrainConfig(epochs=1, supervised_dcd=2.0, supervised_fscore=3.0, fscore_softness=0.5)
    log = Trainer(SMALL, cfg, progress=False).train_step(batch)
    pred, gt = seen[-1].detach(), batch["gt"]
    assert log["soft_f"] == pytest.approx(soft_fscore_loss(pred, gt, 1e-3, 0.5).item(), rel=1e-5)
    expected = chamfer_l1(pred, gt).item() + 2.0 * density_aware_chamfer(pred, gt).item() + 3.0 * log["soft_f"]
    assert log["loss"] == pytest.approx(expected, rel=1e-5)
    for bad, field in ((dict(supervised_fscore=-1.0), "supervised_fscore"),
                       (dict(mode="weak", supervised_fscore=1.0), "supervised_fscore"),
                       (dict(fscore_softness=0.0), "fscore_softness")):
        with pytest.raises(ValueError, match=field):
            TrainConfig(**bad)


@pytest.mark.parametrize("field, value", [("epochs", 0), ("batch_size", 0), ("save_every", 0),
                                          ("log_every", 0), ("lr", 0.0), ("lr", -1e-3)])
def test_train_config_refuses_values_that_would_train_nothing(field, value):
    """A run of zero epochs or batches, a zero lr or a zero checkpoint period is refused when
    the config is made, with the field named, not found out mid-run."""
    with pytest.raises(ValueError, match=f"^{field} must be"):
        TrainConfig(**{field: value})
    TrainConfig(**{field: 1 if field != "lr" else 1e-3})  # the smallest sensible value is fine


def test_cuda_index_is_one_gpu_per_process():
    """cuda:LOCAL_RANK among the visible GPUs, the only one where each process sees one, and
    one-line refusals where a choice would put ranks on one GPU or on a GPU that is not there."""
    from xmfnet.distributed import cuda_index

    assert cuda_index(None, 3, 8, 8) == 3  # torchrun --nproc_per_node 8, all GPUs visible
    assert cuda_index(None, 3, 8, 1) == 0  # per-rank CUDA_VISIBLE_DEVICES: cuda:3 does not exist
    assert cuda_index(1, 0, 1, 2) == 1  # one process may pick its GPU
    for args, text in [((1, 0, 2, 8), "would put every process on one GPU"),
                       ((None, 3, 8, 2), "LOCAL_RANK 3 but 2 CUDA device(s) visible"),
                       ((2, 0, 1, 2), "only 2 CUDA device(s) visible"),
                       ((None, 0, 1, 0), "no CUDA device is available")]:
        with pytest.raises(ValueError, match=re.escape(text)):
            cuda_index(*args)


def test_device_index_under_torchrun_is_refused_in_one_line(tmp_path, monkeypatch):
    from xmfnet.distributed import init_distributed

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    with pytest.raises(ValueError, match="cuda:0 under torchrun would put every process on one GPU"):
        init_distributed("cuda:0")


class SyncCounter:
    """Counts the calls that make a CUDA host wait for the device (reading a tensor's value
    on the host), patched onto torch for the duration of a ``with`` block; on the CPU they are
    free but the same calls sync on a GPU."""

    # (not .numpy(): the CPU kernels' own bridge; on a CUDA tensor it raises instead of syncing)
    TENSOR = ("item", "tolist", "__bool__", "__int__", "__float__", "__index__", "nonzero", "cpu")
    TORCH = ("nonzero", "bincount", "unique", "masked_select", "argwhere")

    def __init__(self, monkeypatch, host_tensors=()):
        # host_tensors: tensors that live on the host on a GPU too (Adam's step counts are CPU
        # tensors whatever the parameters' device): reading them waits for nothing.
        self.monkeypatch, self.calls, self.host = monkeypatch, [], {id(t) for t in host_tensors}

    paused = False

    def host_side(self, fn):
        """``fn`` with counting off: for the weak mode's augmentations, which by contract draw
        their random numbers from the trainer's CPU generator (test stand-ins read them)."""
        def run(*args):
            was, self.paused = self.paused, True
            try:
                return fn(*args)
            finally:
                self.paused = was
        return run

    def _wrap(self, name, fn):
        def counted(*args, **kwargs):
            if not self.paused and not (args and id(args[0]) in self.host):
                self.calls.append(name)
            return fn(*args, **kwargs)
        return counted

    def __enter__(self):
        for name in self.TENSOR:
            self.monkeypatch.setattr(torch.Tensor, name, self._wrap(f"Tensor.{name}", getattr(torch.Tensor, name)))
        for name in self.TORCH:
            self.monkeypatch.setattr(torch, name, self._wrap(f"torch.{name}", getattr(torch, name)))
        getitem = torch.Tensor.__getitem__

        def index(t, key):  # a boolean mask's result size is read on the host
            keys = key if isinstance(key, tuple) else (key,)
            if not self.paused and any(isinstance(k, torch.Tensor) and k.dtype == torch.bool for k in keys):
                self.calls.append("boolean mask")
            return getitem(t, key)
        self.monkeypatch.setattr(torch.Tensor, "__getitem__", index)
        return self

    def __exit__(self, *exc):
        self.monkeypatch.undo()


@pytest.mark.parametrize("mode", ["supervised", "supervised-dcd", "weak"])
def test_training_step_makes_no_host_sync(mode, monkeypatch):
    """The optimizer step (losses, backward, clipping, Adam) reads no tensor value on the host;
    fit reads the losses on logging steps only."""
    batch = make_batch(2, seed=5)
    counter = SyncCounter(monkeypatch)
    if mode == "weak":
        tr = Trainer(SMALL_WEAK, weak_config(grad_clip=1.0), resample=counter.host_side(simple_resample),
                     mixup=counter.host_side(simple_mixup), progress=False)
    else:
        tr = Trainer(SMALL, TrainConfig(grad_clip=1.0, supervised_dcd=2.0 if mode == "supervised-dcd" else 0.0),
                     progress=False)
    for _ in range(2):  # first steps (of each phase): one-time set-ups (Adam state, caches)
        tr.train_step(batch)
    for _ in range(2):  # weak: an L_PC and an L_I step
        steps = [state["step"] for state in tr.optimizer.state.values()]
        assert all(t.device.type == "cpu" for t in steps)
        counter.calls, counter.host = [], {id(t) for t in steps}
        with counter:
            logs = tr.train_step_tensors(batch)
        assert counter.calls == [], (tr.phase(tr.step - 1), counter.calls)
        assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for v in logs.values())
