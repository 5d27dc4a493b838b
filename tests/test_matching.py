"""Fused feature matching (Rust) against numpy's matmul + argmax."""

from __future__ import annotations

import numpy as np
import pytest

from kneereg import _core


@pytest.mark.parametrize("p,n,d", [(1, 1, 1), (300, 4096, 16), (129, 33, 7), (64, 17, 64)])
def test_matches_numpy_argmax(p: int, n: int, d: int) -> None:
    rng = np.random.default_rng(p + n + d)
    a = rng.normal(size=(p, d)).astype(np.float32)
    b = rng.normal(size=(n, d)).astype(np.float32)
    best, score, back = _core.match_features(a, b, True)
    sim = a.astype(np.float64) @ b.T.astype(np.float64)
    # float32 sums in another order: compare where the top two differ by more than rounding
    top2 = np.sort(sim, 1)[:, -2:] if n > 1 else np.concatenate([sim - 1, sim], 1)
    clear = top2[:, 1] - top2[:, 0] > 1e-4
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(best[clear], sim.argmax(1)[clear])
    np.testing.assert_allclose(score, sim[np.arange(p), best], rtol=1e-5, atol=1e-5)
    col = np.sort(sim, 0)[-2:] if p > 1 else np.concatenate([sim - 1, sim], 0)
    clear_b = col[1] - col[0] > 1e-4
    np.testing.assert_array_equal(back[clear_b], sim.argmax(0)[clear_b])
    assert _core.match_features(a, b)[2] is None


def test_ties_keep_the_lowest_index_like_numpy() -> None:
    a = np.ones((3, 4), np.float32)
    b = np.zeros((40, 4), np.float32)
    b[[7, 21, 39]] = 1.0
    best, score, back = _core.match_features(a, b, True)
    assert best.tolist() == [7, 7, 7] and score.tolist() == [4.0, 4.0, 4.0]
    assert back[7] == 0 and back[0] == 0


def test_bad_input_names_the_argument() -> None:
    a = np.zeros((5, 16), np.float32)
    with pytest.raises(ValueError, match="point_features"):
        _core.match_features(a, np.zeros((5, 8), np.float32))
    with pytest.raises(ValueError, match="pixel_features: expected shape"):
        _core.match_features(np.zeros(16, np.float32), a)
    with pytest.raises(ValueError, match="non-finite"):
        _core.match_features(np.full((2, 16), np.nan, np.float32), a)
    with pytest.raises(ValueError, match="at least one point"):
        _core.match_features(a, np.zeros((0, 16), np.float32))
    with pytest.raises(TypeError):
        _core.match_features(a.astype(np.float64), a)
    best, score, back = _core.match_features(np.zeros((0, 16), np.float32), a, True)
    assert best.shape == (0,) and back is not None and (back == -1).all()
