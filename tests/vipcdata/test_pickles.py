"""`.dat` pickles readable under numpy 1.x and 2.x, and `vipc repair-pickles` for older trees."""

import pickle

import numpy as np
from click.testing import CliRunner

from vipcdata import layout
from vipcdata.cli import main as vipc


def test_dat_bytes_name_numpy_core_and_keep_the_array_bytes():
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    data = layout.dat_bytes(pts)
    assert b"numpy._core" not in data and b"numpy.core.multiarray" in data
    native = pickle.dumps(pts, protocol=2)  # what numpy itself writes under this numpy
    # Only the module name differs: everything from the reconstructor's name on is numpy's own.
    assert data[data.index(b"_reconstruct\n"):] == native[native.index(b"_reconstruct\n"):]
    np.testing.assert_array_equal(pickle.loads(data), pts)


def test_generated_tree_pickles_need_no_numpy_2(small_tree):
    files = list((small_tree / layout.PARTIAL_DIR).rglob("*.dat")) + list((small_tree / layout.GT_DIR).rglob("*.dat"))
    assert files and not any(b"numpy._core" in f.read_bytes() for f in files)


def test_repair_pickles_rewrites_numpy2_files_atomically(tmp_path):
    rng = np.random.default_rng(1)
    clouds = {}
    for i, sub in enumerate((layout.PARTIAL_DIR, layout.GT_DIR)):
        d = tmp_path / "tree" / sub / "02691156" / "m0"
        d.mkdir(parents=True)
        for v in range(2):
            pts = rng.normal(size=(20 + v, 3)).astype(np.float32)
            clouds[d / f"{v:02d}.dat"] = pts
            data = pickle.dumps(pts, protocol=2)
            if i == 1 and v == 1:
                data = layout.dat_bytes(pts)  # already fine: left alone
            (d / f"{v:02d}.dat").write_bytes(data)
    old = sum(b"numpy._core" in p.read_bytes() for p in clouds)
    result = CliRunner().invoke(vipc, ["repair-pickles", str(tmp_path / "tree")])
    assert result.exit_code == 0, result.output
    assert f"{old} of 4 files rewritten" in result.output
    for path, pts in clouds.items():
        data = path.read_bytes()
        assert b"numpy._core" not in data
        np.testing.assert_array_equal(layout.read_dat(path), pts)
        assert data == layout.dat_bytes(pts)
    assert not list((tmp_path / "tree").rglob(".*repair*"))
    again = CliRunner().invoke(vipc, ["repair-pickles", str(tmp_path / "tree")])
    assert "0 of 4 files rewritten" in again.output
    empty = CliRunner().invoke(vipc, ["repair-pickles", str(tmp_path)])
    assert empty.exit_code == 2 and "no .dat files" in empty.output
