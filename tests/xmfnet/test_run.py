"""xmfnet.run: a RunSpec's values resolved once, and refusals naming their field."""

import pytest

from xmfnet.config import RECIPES, get_config
from xmfnet.run import (
    DataSpec,
    LoopSpec,
    ModelSpec,
    RecipeSpec,
    RunSpec,
    SpecError,
    build,
    pair_config,
)
from xmfnet.synthetic import make_batch


def test_the_recipe_and_the_loop_make_one_train_config():
    spec = RunSpec(recipe=RecipeSpec(mode="weak", name="reference-code", options={"batch_size": 8, "seed": 3}))
    cfg = spec.train_config()
    assert cfg == RECIPES["reference-code"].train_config("weak", batch_size=8, seed=3)
    assert cfg.epochs == 201 and cfg.batch_size == 8  # the recipe's epochs, the loop's batch
    assert spec.preset == "paper-weak" and spec.model_config() == get_config("paper-weak")
    uni = RunSpec(model=ModelSpec(preset="small", unimodal=True))
    assert uni.model_config() == get_config("small", unimodal=True) and uni.preset == "small"
    with pytest.raises(SpecError) as e:
        RunSpec(recipe=RecipeSpec(options={"batch_size": 0})).train_config()
    assert e.value.field == "batch_size"


def test_pairs_take_the_networks_point_count_and_image_size():
    cfg = get_config("small")
    pairs = pair_config(cfg, "aligned", stored_points=cfg.output_points)
    assert (pairs.policy, pairs.points, pairs.image_size) == ("aligned", cfg.num_points, cfg.image_size)
    assert pairs.stored_partial_points == cfg.output_points
    with pytest.raises(SpecError) as e:
        pair_config(cfg, sensor="lidar")
    assert e.value.field == "sensor"


def test_build_refuses_with_the_field_at_fault(tmp_path):
    small = ModelSpec(preset="small")
    with pytest.raises(SpecError) as e:
        build(RunSpec(data=DataSpec(shards=str(tmp_path / "none")), model=small, loop=LoopSpec(progress=False)))
    assert e.value.field == "shards" and "does not exist" in str(e.value)
    with pytest.raises(SpecError) as e:
        build(RunSpec(model=ModelSpec(preset="small", unimodal=True, image_weights=str(tmp_path / "w.pth"))))
    assert e.value.field == "image_weights"
    run = build(RunSpec(model=small, loop=LoopSpec(progress=False)), batches=[make_batch(2)])
    assert run.trainer.config.batch_size == RECIPES["paper"].train_config("supervised").batch_size
    run.fit(1)
    assert (run.trainer.epoch, run.trainer.step) == (1, 1)


def test_ignored_options_name_each_option_that_changes_nothing():
    from xmfnet.run import DataSpec, ignored_options

    assert ignored_options(DataSpec(), cameras_used=False) == []
    idle = DataSpec(backgrounds_dir="bg", realism="calibration", sensor_noise="per-epoch",
                    silhouette_source="threshold")
    found = ignored_options(idle, cameras_used=False)
    assert [m.split()[0] for m in found] == ["--backgrounds-dir", "--realism", "--sensor-noise",
                                             "--silhouette-source"]
    # with the rendering loss, calibration and the silhouette source do change the run
    assert [m.split()[0] for m in ignored_options(idle, cameras_used=True)] == \
        ["--backgrounds-dir", "--sensor-noise"]
