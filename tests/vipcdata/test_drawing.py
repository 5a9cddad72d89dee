"""The completion picture: which points count as added, and where each colour lands."""

import numpy as np

from vipcdata.drawing import ADDED, TRUTH, added_points, comparison_picture, nearest_distances


def plane_and_cap(rng):
    """A 20 x 20 grid on z = 0 (the partial) and 50 points on a cap above it (what was added)."""
    g = np.linspace(-0.5, 0.5, 20)
    plane = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3)
    cap = rng.uniform([-0.4, -0.4, 0.3], [0.4, 0.4, 0.7], size=(50, 3))
    return plane, cap


def test_nearest_distances_matches_a_loop():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(37, 3)), rng.normal(size=(53, 3))
    loop = [min(np.linalg.norm(p - q) for q in b) for p in a]
    assert np.allclose(nearest_distances(a, b, chunk=8), loop)
    others = [min(np.linalg.norm(p - q) for j, q in enumerate(a) if j != i) for i, p in enumerate(a)]
    assert np.allclose(nearest_distances(a, a, chunk=8, exclude_self=True), others)


def test_added_points_are_the_ones_off_the_partial():
    rng = np.random.default_rng(1)
    plane, cap = plane_and_cap(rng)
    completed = np.concatenate([plane[::2] + rng.normal(size=(200, 3)) * 0.002, cap])
    mask = added_points(plane, completed)
    assert not mask[:200].any()
    assert mask[200:].all()


def test_picture_colours_added_points_and_shows_the_truth_beside():
    rng = np.random.default_rng(2)
    plane, cap = plane_and_cap(rng)
    completed = np.concatenate([plane, cap])
    size = 96

    def has(img, rgb):
        """Some pixel of this hue (the picture darkens far points, so compare colour ratios)."""
        px = img.reshape(-1, 3).astype(float)
        px = px[px.max(-1) > 60]  # not the captions' dark grey
        return bool((np.abs(px / px.max(-1, keepdims=True) - np.divide(rgb, max(rgb))).max(-1)
                     < 0.08).any())

    pic = comparison_picture(plane, completed, gt=completed, size=size, azimuths=(30.0, 150.0))
    assert pic.shape == (2 * size, 3 * size, 3)
    for row in range(2):
        tiles = [pic[row * size:(row + 1) * size, c * size:(c + 1) * size] for c in range(3)]
        assert not has(tiles[0], ADDED) and has(tiles[1], ADDED)  # added: the completion only
        assert has(tiles[2], TRUTH) and not has(tiles[1], TRUTH)
    nothing_added = comparison_picture(plane, plane, size=size, azimuths=(30.0,))
    assert nothing_added.shape == (size, 2 * size, 3)
    assert not has(nothing_added, ADDED)
