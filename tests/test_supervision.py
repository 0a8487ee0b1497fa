"""FB-S targets (paper and authors presets) and the sigmoid focal loss."""

import numpy as np
import pytest

from rote.method.fbs import fbs_targets
from rote.models.losses import sigmoid_focal_loss

torch = pytest.importorskip("torch")


def test_paper_preset_hand_worked():
    # labels: bg, car, ped, bg, ignore, car ; tau:    0.1, 0.9, 0.5, 0.5, 0.95, 0.1
    labels = np.array([0, 1, 2, 0, -1, 1])
    tau = np.array([0.1, 0.9, 0.5, 0.5, 0.95, 0.1])
    t, w = fbs_targets(labels, tau, 3)
    want = np.array(
        [
            [1, 1, 1],  # non-persistent background -> all ones
            [0, 0, 0],  # persistent car point -> background
            [0, 1, 0],  # uncertain: unchanged
            [0, 0, 0],  # uncertain background: unchanged
            [0, 0, 0],  # ignored
            [1, 0, 0],
        ],
        np.float32,
    )
    np.testing.assert_array_equal(t, want)
    # Positives after the change: points 0, 2, 5 -> normaliser 3; ignored weight 0.
    np.testing.assert_allclose(w, np.array([1, 1, 1, 1, 0, 1]) / 3, rtol=1e-6)
    assert t.dtype == np.float32 and w.dtype == np.float32


def test_authors_preset_hand_worked():
    labels = np.array([0, 1, 2, 0, -1, 1, 0])
    tau = np.array([0.1, 0.9, 0.5, 0.5, 0.95, 0.1, 0.8])
    t, w = fbs_targets(labels, tau, 3, preset="authors")
    want = np.array([[1, 1, 1], [0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0]], np.float32)
    np.testing.assert_array_equal(t, want)
    # Band 0.2 <= tau < 0.8 (points 2, 3) out of the loss; tau == 0.8 is background
    # (>= tau_U); all-ones point 0 weighted 0.1; normaliser = points with tau < 0.2 -> 2.
    np.testing.assert_allclose(w, np.array([0.1, 1, 0, 0, 0, 1, 1]) / 2, rtol=1e-6)


def _direct(labels, tau, c, lo, hi, preset):
    n = len(labels)
    t = np.zeros((n, c))
    w = np.zeros(n)
    pos = 0
    for i in range(n):
        if labels[i] > 0:
            t[i, labels[i] - 1] = 1
        if labels[i] < 0:
            continue
        w[i] = 1
        if preset == "paper":
            if tau[i] > hi:
                t[i] = 0
            elif tau[i] < lo and labels[i] == 0:
                t[i] = 1
            pos += t[i].max() > 0
        else:
            if lo <= tau[i] < hi:
                w[i] = 0
            if tau[i] >= hi:
                t[i] = 0
            if tau[i] < lo:
                pos += 1
                if labels[i] == 0:
                    t[i] = 1
                    w[i] = 0.1
    return t, w / max(pos, 1)


@pytest.mark.parametrize("preset", ["paper", "authors"])
def test_against_direct_formula(preset):
    rng = np.random.default_rng(0)
    for trial in range(20):
        n, c = int(rng.integers(0, 300)), int(rng.integers(1, 5))
        labels = rng.integers(-1, c + 1, n)
        tau = rng.random(n)
        tau[rng.random(n) < 0.1] = rng.choice([0.0, 0.2, 0.8, 1.0])  # boundary values
        lo, hi = sorted(rng.random(2))
        t, w = fbs_targets(labels, tau, c, tau_l=lo, tau_u=hi, preset=preset)
        tr, wr = _direct(labels, tau, c, lo, hi, preset)
        np.testing.assert_array_equal(t, tr)
        np.testing.assert_allclose(w, wr, rtol=1e-6)


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(ppscore=np.array([0.1, np.nan])), "non-finite"),
        (dict(ppscore=np.array([0.1, 1.5])), r"in \[0, 1\]"),
        (dict(ppscore=np.array([0.1])), "shape"),
        (dict(point_labels=np.array([0, 4])), "in -1..3"),
        (dict(point_labels=np.array([0.5, 1.0])), "integers"),
        (dict(tau_l=0.9, tau_u=0.1), "must not exceed"),
        (dict(preset="other"), "preset"),
        (dict(num_classes=0), "num_classes"),
    ],
)
def test_bad_input(kwargs, msg):
    args = dict(point_labels=np.array([0, 1]), ppscore=np.array([0.1, 0.5]), num_classes=3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=msg):
        fbs_targets(**args)


def _focal_direct(x, y, w, alpha, gamma):
    p = 1 / (1 + np.exp(-x))
    at = y * alpha + (1 - y) * (1 - alpha)
    pt = y * p + (1 - y) * (1 - p)
    return -(at * (1 - pt) ** gamma * (y * np.log(p) + (1 - y) * np.log(1 - p))) * w[:, None]


def test_focal_loss_against_direct_formula():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 3, (200, 3))
    y = (rng.random((200, 3)) < 0.3).astype(float)
    y[:5] = 1.0  # all-ones rows
    w = rng.random(200)
    for alpha, gamma in [(0.25, 2.0), (0.5, 0.0), (0.9, 1.5)]:
        got = sigmoid_focal_loss(torch.tensor(x), torch.tensor(y), torch.tensor(w), alpha, gamma, reduction="none")
        np.testing.assert_allclose(got.numpy(), _focal_direct(x, y, w, alpha, gamma), rtol=1e-10, atol=1e-12)
        total = sigmoid_focal_loss(torch.tensor(x), torch.tensor(y), torch.tensor(w), alpha, gamma)
        assert total.item() == pytest.approx(_focal_direct(x, y, w, alpha, gamma).sum(), rel=1e-10)


def test_focal_loss_stable_and_gradients():
    x = torch.tensor([[80.0, -80.0, 0.0]], dtype=torch.float64)
    y = torch.tensor([[0.0, 1.0, 1.0]], dtype=torch.float64)
    loss = sigmoid_focal_loss(x, y, torch.ones(1, dtype=torch.float64), reduction="none")
    assert torch.isfinite(loss).all() and loss[0, 0] > 10 and loss[0, 1] > 10
    # Confident and right: near zero loss.
    assert sigmoid_focal_loss(torch.tensor([[30.0]]), torch.tensor([[1.0]]), torch.ones(1)).item() < 1e-10
    xs = torch.randn(20, 3, dtype=torch.float64, requires_grad=True)
    ys = (torch.rand(20, 3) < 0.4).double()
    ws = torch.rand(20, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: sigmoid_focal_loss(a, ys, ws), (xs,))
    # The gradient pushes logits towards the targets.
    xs2 = torch.zeros(4, 1, dtype=torch.float64, requires_grad=True)
    sigmoid_focal_loss(
        xs2, torch.tensor([[1.0], [1.0], [0.0], [0.0]], dtype=torch.float64), torch.ones(4, dtype=torch.float64)
    ).backward()
    assert (xs2.grad[:2] < 0).all() and (xs2.grad[2:] > 0).all()


def test_fbs_with_focal_loss_end_to_end():
    labels = np.array([0, 1, 0, 2])
    tau = np.array([0.05, 0.1, 0.95, 0.5])
    t, w = fbs_targets(labels, tau, 2, preset="authors")
    loss = sigmoid_focal_loss(torch.zeros(4, 2), torch.from_numpy(t), torch.from_numpy(w))
    assert loss.item() == pytest.approx(
        _focal_direct(np.zeros((4, 2)), t.astype(float), w.astype(float), 0.25, 2.0).sum(), rel=1e-6
    )


def test_focal_loss_bad_input():
    with pytest.raises(ValueError, match="shape"):
        sigmoid_focal_loss(torch.zeros(3, 2), torch.zeros(3, 3), torch.ones(3))
    with pytest.raises(ValueError, match="weights"):
        sigmoid_focal_loss(torch.zeros(3, 2), torch.zeros(3, 2), torch.ones(2))
    with pytest.raises(ValueError, match="alpha"):
        sigmoid_focal_loss(torch.zeros(3, 2), torch.zeros(3, 2), torch.ones(3), alpha=2)
    with pytest.raises(ValueError, match="torch.Tensor"):
        sigmoid_focal_loss(np.zeros((3, 2)), torch.zeros(3, 2), torch.ones(3))


def test_the_authors_preset_under_its_old_name():
    import rote.method.fbs as fbs
    from rote.models import load_config

    labels, tau = np.array([0, 1, 0, -1]), np.array([0.1, 0.5, 0.9, 0.1])
    with pytest.warns(DeprecationWarning, match="FB-S preset 'reference' is deprecated.*'authors'"):
        old = fbs_targets(labels, tau, 2, preset="reference")
    new = fbs_targets(labels, tau, 2, preset="authors")
    np.testing.assert_array_equal(old[0], new[0])
    np.testing.assert_array_equal(old[1], new[1])
    with pytest.warns(DeprecationWarning, match="fbs.PRESETS is deprecated"):
        assert fbs.PRESETS == fbs.FBS_PRESETS == ("paper", "authors")
    cfg = load_config("small")
    cfg["model"]["point_head"]["fbs"]["preset"] = "reference"
    with pytest.warns(DeprecationWarning, match="fbs.preset 'reference' is deprecated"):
        assert load_config(cfg)["model"]["point_head"]["fbs"]["preset"] == "authors"
    cfg["model"]["point_head"]["fbs"]["preset"] = "oracle"
    with pytest.raises(ValueError, match="must be 'paper' or 'authors'"):
        load_config(cfg)
