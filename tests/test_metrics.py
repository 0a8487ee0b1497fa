"""rote.eval.auroc.auroc against the direct pairwise definition:
P(score of a positive > score of a negative) + 1/2 P(equal)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rote.eval.auroc import auroc


def ref_auroc(scores, labels) -> float:
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels).astype(bool)
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    diff = pos[:, None] - neg[None, :]
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / (len(pos) * len(neg)))


@pytest.mark.parametrize("seed", range(5))
def test_random_continuous_scores(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 400))
    y = rng.random(n) < rng.uniform(0.1, 0.9)
    y[:2] = [True, False]
    s = rng.normal(size=n) + 0.8 * y
    assert auroc(s, y) == pytest.approx(ref_auroc(s, y), abs=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_heavily_tied_scores(seed):
    rng = np.random.default_rng(100 + seed)
    n = 300
    y = rng.random(n) < 0.3
    s = rng.integers(0, 4, n).astype(np.float64) + y * rng.integers(0, 2, n)
    want = ref_auroc(s, y)
    assert auroc(s, y) == pytest.approx(want, abs=1e-12)
    # The ties matter: counting them as 0 or 1 would give something else.
    diff = s[y][:, None] - s[~y][None, :]
    assert (diff == 0).sum() > 0


def test_small_known_values():
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert auroc([1, 2, 3, 4], [0, 0, 1, 1]) == 1.0
    assert auroc([1, 2, 3, 4], [1, 1, 0, 0]) == 0.0
    assert auroc([5, 5, 5, 5], [1, 0, 1, 0]) == 0.5
    assert auroc([1, 2, 2, 3], [0, 1, 0, 1]) == pytest.approx((1 + 0.5 + 1 + 1) / 4)


def test_label_types():
    rng = np.random.default_rng(7)
    s = rng.normal(size=50)
    y = rng.random(50) < 0.5
    want = ref_auroc(s, y)
    assert auroc(s, y) == pytest.approx(want, abs=1e-12)
    assert auroc(s, y.astype(int)) == pytest.approx(want, abs=1e-12)
    assert auroc(s.astype(np.float32), y.tolist()) == pytest.approx(ref_auroc(s.astype(np.float32), y), abs=1e-12)


def test_invariant_to_order_and_monotone_transforms():
    rng = np.random.default_rng(8)
    s = rng.normal(size=200)
    y = rng.random(200) < 0.4
    a = auroc(s, y)
    perm = rng.permutation(200)
    assert auroc(s[perm], y[perm]) == pytest.approx(a, abs=1e-12)
    assert auroc(np.exp(s), y) == pytest.approx(a, abs=1e-12)
    assert auroc(-s, y) == pytest.approx(1 - a, abs=1e-12)


@pytest.mark.parametrize("labels", [[1, 1, 1], [0, 0, 0], [True, True, True]])
def test_one_class_absent_is_nan(labels):
    assert math.isnan(auroc([0.1, 0.5, 0.9], labels))


def test_empty_is_nan():
    assert math.isnan(auroc([], []))


def test_length_mismatch():
    with pytest.raises(ValueError, match="length"):
        auroc([0.1, 0.2, 0.3], [0, 1])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_scores(bad):
    with pytest.raises(ValueError, match="NaN or inf"):
        auroc([0.1, bad, 0.3], [0, 1, 1])
