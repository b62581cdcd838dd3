"""Eq. (1)–(3) of paper 002 against hand-computed values and brute-force definitions."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from core.perception.unet import UNet
from core.training.thread_losses import (
    consistency_loss,
    contour_loss,
    cross_entropy,
    ema_decay,
    ema_update,
    generalised_dice,
    lovasz_hinge,
    sigmoid_rampup,
    supervised_loss,
)

LN3 = math.log(3.0)


def t(values, shape):
    return torch.tensor(values, dtype=torch.float64).reshape(shape)


def test_cross_entropy_by_hand():
    # −log σ(0) = ln 2 ; −log(1 − σ(ln 3)) = ln 4
    assert cross_entropy(t([0.0, LN3], (1, 1, 1, 2)), t([1, 0], (1, 1, 1, 2))).item() == pytest.approx(1.5 * math.log(2))


def test_generalised_dice_by_hand():
    # p = (0.5, 0.75), g = (1, 0): w = (1, 1); num = 0.5 + 0.25; den = 2.25 + 1.75 → 1 − 1.5/4
    assert generalised_dice(t([0.0, LN3], (1, 1, 1, 2)), t([1, 0], (1, 1, 1, 2))).item() == pytest.approx(0.625, abs=1e-5)
    # imbalance: g = (1, 0, 0, 0), p = 0.5: w = (1, 1/9); num = 0.5 + 1.5/9; den = 3 + 5/9
    got = generalised_dice(torch.zeros(1, 1, 2, 2, dtype=torch.float64), t([1, 0, 0, 0], (1, 1, 2, 2))).item()
    assert got == pytest.approx(1 - 2 * (0.5 + 1.5 / 9) / (3 + 5 / 9), abs=1e-5)
    # a perfect, confident prediction has (almost) no loss
    g = t([1, 0, 0, 1], (1, 1, 2, 2))
    assert generalised_dice(40 * (2 * g - 1), g).item() < 1e-5


def _jaccard_loss(mispredicted: np.ndarray, gt: np.ndarray) -> float:
    """Δ_J(M) = |M| / |{y = 1} ∪ M| (0 for the empty set)."""
    union = np.count_nonzero(gt | mispredicted)
    return np.count_nonzero(mispredicted) / union if union else 0.0


def _lovasz_extension_brute(m: np.ndarray, gt: np.ndarray) -> float:
    """∫_0^∞ Δ_J({i : m_i ≥ τ}) dτ for m ≥ 0, by integrating the step function over its levels."""
    levels = np.unique(np.concatenate([m, [0.0]]))[::-1]
    return sum((hi - lo) * _jaccard_loss(m >= hi, gt) for hi, lo in zip(levels[:-1], levels[1:]))


def test_lovasz_hinge_equals_the_lovasz_extension_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.normal(0, 1.5, size=8)
        y = rng.integers(0, 2, size=8).astype(bool)
        m = np.maximum(1 - x * (2 * y - 1), 0)
        got = lovasz_hinge(t(x, (1, 1, 2, 4)), t(y, (1, 1, 2, 4))).item()
        assert got == pytest.approx(_lovasz_extension_brute(m, y), abs=1e-9)


def test_lovasz_hinge_known_values_and_per_image_mean():
    y = t([1, 0, 0, 1], (1, 1, 2, 2))
    assert lovasz_hinge(5 * (2 * y - 1), y).item() == 0.0             # every margin ≥ 1: no loss
    assert lovasz_hinge(-(2 * y - 1), y).item() == pytest.approx(2.0)  # all errors 2, Δ_J(all) = 1
    # the Lovász extension interpolates Δ_J: binary errors {0, 1} give exactly the Jaccard loss
    x = t([0, -1, 0, 5], (1, 1, 2, 2))  # pixel 0 (thread) and pixel 2 (background) at error 1, others 0
    assert lovasz_hinge(x, y).item() == pytest.approx(2 / 3)  # |M| = 2, |G ∪ M| = 3
    both = lovasz_hinge(torch.cat([x, -(2 * y - 1)]), torch.cat([y, y])).item()
    assert both == pytest.approx((2 / 3 + 2.0) / 2)


def test_supervised_loss_is_the_weighted_sum_of_eq2():
    rng = torch.Generator().manual_seed(0)
    x = torch.randn(2, 1, 8, 8, generator=rng, dtype=torch.float64)
    y = (torch.rand(2, 1, 8, 8, generator=rng) > 0.8).double()
    expect = 0.2 * cross_entropy(x, y) + 0.4 * generalised_dice(x, y) + 0.4 * lovasz_hinge(x, y)
    assert supervised_loss(x, y).item() == pytest.approx(expect.item())


def test_contour_loss_by_hand():
    logit = lambda p: math.log(p / (1 - p))  # noqa: E731
    # a rising edge predicted rising by 0.5: −log(ε + 0.5), one unit of contour
    g = t([0, 1, 1], (1, 1, 1, 3))
    x = t([logit(0.1), logit(0.6), logit(0.6)], (1, 1, 1, 3))
    assert contour_loss(x, g).item() == pytest.approx(-math.log(1e-4 + 0.5), rel=1e-6)
    # a falling edge predicted falling by 0.7
    g = t([1, 0], (1, 1, 1, 2))
    x = t([logit(0.9), logit(0.2)], (1, 1, 1, 2))
    assert contour_loss(x, g).item() == pytest.approx(-math.log(1e-4 + 0.7), rel=1e-6)
    # an edge predicted the wrong way is punished as −log ε
    assert contour_loss(x, 1 - g).item() == pytest.approx(-math.log(1e-4), rel=1e-6)
    # vertical edges count in v as in u
    g = t([0, 1], (1, 1, 2, 1))
    x = t([logit(0.1), logit(0.6)], (1, 1, 2, 1))
    assert contour_loss(x, g).item() == pytest.approx(-math.log(1e-4 + 0.5), rel=1e-6)


def test_consistency_loss_value_and_no_gradient_to_the_teacher():
    s = torch.zeros(1, 1, 1, 2, dtype=torch.float64, requires_grad=True)
    te = torch.full((1, 1, 1, 2), LN3, dtype=torch.float64, requires_grad=True)
    loss = consistency_loss(s, te)
    assert loss.item() == pytest.approx(0.0625)  # (0.5 − 0.75)²
    loss.backward()
    assert te.grad is None and s.grad is not None and torch.all(s.grad < 0)


def test_ema_update_and_decay():
    torch.manual_seed(0)
    student, teacher = UNet(base=2, depth=2), UNet(base=2, depth=2)
    student.train()
    student(torch.randn(2, 3, 8, 8))  # changes BatchNorm running statistics
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    ema_update(teacher, student, 0.9)
    after, s = teacher.state_dict(), student.state_dict()
    for k, v in before.items():
        if v.is_floating_point():
            assert torch.allclose(after[k], 0.9 * v + 0.1 * s[k])
        else:
            assert torch.equal(after[k], s[k])
    assert ema_decay(0) == 0.0 and ema_decay(9) == pytest.approx(0.9) and ema_decay(10_000) == 0.99
    with pytest.raises(ValueError, match="alpha"):
        ema_update(teacher, student, 1.5)


def test_sigmoid_rampup():
    assert sigmoid_rampup(0, 100, 2.0) == pytest.approx(2.0 * math.exp(-5))
    assert sigmoid_rampup(50, 100) == pytest.approx(math.exp(-1.25))
    assert sigmoid_rampup(100, 100, 0.5) == 0.5 and sigmoid_rampup(7, 0, 0.5) == 0.5
    values = [sigmoid_rampup(i, 100) for i in range(101)]
    assert all(a < b for a, b in itertools.pairwise(values))


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="B×1×H×W"):
        supervised_loss(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 4))
    with pytest.raises(ValueError, match="shape"):
        contour_loss(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 5))
    with pytest.raises(ValueError, match="shape"):
        consistency_loss(torch.zeros(1, 1, 4, 4), torch.zeros(2, 1, 4, 4))


def test_running_stats_frozen_normalises_by_the_batch_but_keeps_the_statistics():
    from core.training.thread import _running_stats_frozen

    torch.manual_seed(0)
    net = UNet(3, 1, base=4, depth=2, dropout=0.0).train()
    bns = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    before = [(m.running_mean.clone(), m.running_var.clone(), m.momentum) for m in bns]
    x = torch.randn(2, 3, 16, 16) * 3 + 1
    with _running_stats_frozen(net):
        y_frozen = net(x)
    for m, (mean, var, mom) in zip(bns, before):
        assert torch.equal(m.running_mean, mean) and torch.equal(m.running_var, var) and m.momentum == mom
    assert torch.allclose(y_frozen, net(x), atol=1e-6)            # still batch statistics, not running ones
    assert not torch.equal(bns[0].running_mean, before[0][0])      # an ordinary pass updates them
    with _running_stats_frozen(net, frozen=False):
        net(x)
    assert bns[0].momentum == before[0][2]
