"""tools/studies/completion_ceilings.py: the frames it moves clouds into, and its rows on a known case."""

import shutil

import numpy as np
import pytest
import torch

from vipcdata import layout
from xmfnet.ops import nearest_neighbours
from tool_loader import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("studies/completion_ceilings.py")


def keys_of(tree):
    return sorted({k for name in ("train_list.txt", "test_list.txt") for k, _ in layout.read_list(tree / name)},
                  key=str)


def test_world_frame_is_one_frame_for_every_view(tool, small_tree):
    for key in keys_of(small_tree)[:3]:
        gt, parts, rots = tool.world_clouds(small_tree, key)
        for v, rot in enumerate(rots):  # each view's stored GT, moved back, is view 0's
            assert np.allclose(layout.read_dat(layout.gt_path(small_tree, key, v)) @ rot, gt, atol=1e-5)
        # the partials lie on the same surface: nearer the GT than the GT's own spacing allows
        # for points off it (a view's frame left unrotated puts them ~0.5 away)
        g = torch.from_numpy(gt).float()[None]
        for part in parts:
            d = nearest_neighbours(torch.from_numpy(part).float()[None], g).dist_xy.sqrt()
            assert d.median() < 0.05, key


def test_a_test_object_that_is_a_training_object_is_recalled_exactly(tool, small_tree, tmp_path):
    tree = tmp_path / "tree"
    shutil.copytree(small_tree, tree)
    keys = keys_of(tree)
    twin = layout.ObjectKey(keys[0].synset, keys[0].model + "_twin")
    for folder in (layout.PARTIAL_DIR, layout.GT_DIR, layout.VIEW_DIR):
        shutil.copytree(tree / folder / keys[0].synset / keys[0].model, tree / folder / twin.synset / twin.model)
    same = [k for k in keys if k.synset == twin.synset]
    (tree / "train_list.txt").write_text(layout.list_text((k, 0) for k in same))
    (tree / "test_list.txt").write_text(layout.list_text([(twin, 0)]))
    rows = tool.ceilings(tree, points=64, seed=0)
    (cd, f), = rows["oracle: best training shape"][twin.synset]
    assert cd == pytest.approx(0, abs=1e-6) and f == 1.0
    # the twin's partials are closest to the twin's GT in both frames (its own views are candidates)
    for frame in ("world frame", "camera frame"):
        assert all(f == 1.0 for _, f in rows[f"retrieval, {frame}"][twin.synset]), frame
    views = len(layout.read_rendering_metadata(layout.rendering_dir(tree, twin) / "rendering_metadata.txt"))
    assert len(rows["partial, network input"][twin.synset]) == views
    # the stored partial (all 256 points) is scored, not the 64-point input: it covers more
    stored, given = rows["partial, as stored"][twin.synset], rows["partial, network input"][twin.synset]
    assert len(stored) == views and np.mean([f for _, f in stored]) > np.mean([f for _, f in given])
    every, = rows["coverage: every view's partial together"][twin.synset]
    assert 0 < every[0] <= 1 and every[0] >= max(x[0] for x in rows["coverage: one view's stored partial"][twin.synset])


def test_training_shapes_from_another_tree_and_the_world_frame_only(tool, small_tree, tmp_path):
    """--train-data: the bank is the other tree's train split; --frames world skips the camera rows,
    and with as many input points as the GT there is no 'retrieval + partial' row."""
    keys = keys_of(small_tree)
    test_tree, train_tree = tmp_path / "test", tmp_path / "train"
    shutil.copytree(small_tree, test_tree)
    shutil.copytree(small_tree, train_tree)
    key = keys[0]
    (test_tree / "test_list.txt").write_text(layout.list_text([(key, 0)]))
    (test_tree / "train_list.txt").write_text(layout.list_text([(k, 0) for k in keys[1:] if k.synset != key.synset]))
    (train_tree / "train_list.txt").write_text(layout.list_text([(key, 0)]))
    gt_points = len(layout.read_dat(layout.gt_path(small_tree, key, 0)))
    rows = tool.ceilings(test_tree, points=gt_points, seed=0, train_tree=train_tree, frames=("world",))
    (cd, f), = rows["oracle: best training shape"][key.synset]  # test_tree's own train list has no such synset
    assert cd == pytest.approx(0, abs=1e-6) and f == 1.0
    assert all(f == 1.0 for _, f in rows["retrieval, world frame"][key.synset])
    assert not any(name.endswith("camera frame") or name.startswith("retrieval + partial") for name in rows)
