"""The suture-aware loss of paper 002, eq. (1)–(3), for a one-channel (sigmoid) thread U-Net.

    min Σ_L L_S(W(IN), LA) + λ1(t) Σ_L L_cont(W(IN), LA) + λ2(t) Σ_U L_cons(W(IN, sζ), W'(IN, tζ))   (1)
    L_S = w1·L_CE + w2·L_GDice + (1 − w1 − w2)·L_Lovász,  w1 = 0.2, w2 = 0.4                        (2)

* L_CE: binary cross-entropy on the logits (the one-channel form of the two-class CE).
* L_GDice: generalised Dice (Sudre et al. 2017) over the two classes thread / background,
  class weights w_c = 1 / (Σ_i g_ci)², so the 1 % of thread pixels counts as much as the rest.
* L_Lovász: Lovász hinge (Berman et al. 2018), per image: hinge errors e_i = 1 − x_i·y_i
  (x logits, y = ±1), sorted decreasingly, dotted with the gradient of the Lovász extension of
  the Jaccard loss Δ_J(M) = |M| / |{y = 1} ∪ M|. Written here from that definition.
* L_cont (eq. 3): the extracted formula, −Σ ∂LA/∂u · log ∂W/∂u + ∂LA/∂v · log ∂W/∂v, takes logs
  of derivatives that are negative on half of every contour. We read it as a cross-entropy
  between the ground-truth and the predicted finite-difference edges, split by sign so that an
  edge must also point the right way:  −Σ_{d∈{u,v}} [(∂_d LA)⁺ log(ε + (∂_d P)⁺) + (∂_d LA)⁻ log(ε + (∂_d P)⁻)],
  with P the thread probability and (·)⁺, (·)⁻ the positive / negative parts. It is ≥ 0 and is
  eq. (3) where ∂LA > 0. We divide it by Σ|∇LA| (the contour length) so that its scale does not
  depend on the image size.
* L_cons: mean squared difference between the student's and the teacher's probabilities on
  unlabelled images under independent perturbations sζ, tζ (mean teacher, Tarvainen & Valpola
  2017); the teacher is an exponential moving average (EMA) of the student, not trained.
* λ1, λ2: sigmoid ramp-up λ(t) = λ_max·exp(−5 (1 − t/T)²) for t < T (Laine & Aila 2017).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

W1, W2 = 0.2, 0.4  # eq. (2)


def _check(logits: torch.Tensor, target: torch.Tensor) -> None:
    if logits.dim() != 4 or logits.shape[1] != 1:
        raise ValueError(f"logits must be B×1×H×W, got {tuple(logits.shape)}")
    if target.shape != logits.shape:
        raise ValueError(f"target must have the logits' shape {tuple(logits.shape)}, got {tuple(target.shape)}")


def cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy on logits, mean over pixels."""
    _check(logits, target)
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype))


def generalised_dice(logits: torch.Tensor, target: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """1 − 2 Σ_c w_c Σ_i g_ci p_ci / Σ_c w_c Σ_i (g_ci + p_ci), w_c = 1/(Σ_i g_ci)², classes
    thread and background, sums over the whole batch."""
    _check(logits, target)
    p1 = torch.sigmoid(logits).flatten()
    g1 = target.to(logits.dtype).flatten()
    p = torch.stack([p1, 1 - p1])
    g = torch.stack([g1, 1 - g1])
    w = 1.0 / (g.sum(1) ** 2 + eps)
    num = (w * (g * p).sum(1)).sum()
    den = (w * (g + p).sum(1)).sum()
    return 1 - 2 * num / (den + eps)


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovász extension of Δ_J w.r.t. errors sorted decreasingly: the increments
    Δ_J({1..i}) − Δ_J({1..i−1}) along the sorted order (ground truth 0/1 in that order)."""
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.numel() > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


def lovasz_hinge(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Lovász hinge, averaged over the images of the batch."""
    _check(logits, target)
    losses = []
    for x, y in zip(logits.flatten(1), target.to(logits.dtype).flatten(1)):
        signs = 2 * y - 1
        errors = 1 - x * signs
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(F.relu(errors_sorted), lovasz_grad(y[perm])))
    return torch.stack(losses).mean()


def supervised_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_S of eq. (2): 0.2·CE + 0.4·generalised Dice + 0.4·Lovász."""
    return W1 * cross_entropy(logits, target) + W2 * generalised_dice(logits, target) \
        + (1 - W1 - W2) * lovasz_hinge(logits, target)


def contour_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """L_cont, eq. (3) as read in the module docstring, per unit of contour length."""
    _check(logits, target)
    p = torch.sigmoid(logits)
    g = target.to(logits.dtype)
    total = logits.new_zeros(())
    length = logits.new_zeros(())
    for dim in (3, 2):  # u (columns), v (rows)
        dg = torch.diff(g, dim=dim)
        dp = torch.diff(p, dim=dim)
        total = total - (F.relu(dg) * torch.log(eps + F.relu(dp)) + F.relu(-dg) * torch.log(eps + F.relu(-dp))).sum()
        length = length + dg.abs().sum()
    return total / length.clamp_min(1.0)


def consistency_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor) -> torch.Tensor:
    """L_cons: mean squared difference of the probabilities; no gradient reaches the teacher."""
    if student_logits.shape != teacher_logits.shape:
        raise ValueError(f"student and teacher outputs differ in shape: {tuple(student_logits.shape)} vs "
                         f"{tuple(teacher_logits.shape)}")
    return F.mse_loss(torch.sigmoid(student_logits), torch.sigmoid(teacher_logits.detach()))


def distillation_loss(student_logits: torch.Tensor, teacher_probability: torch.Tensor) -> torch.Tensor:
    """Knowledge distillation (Hinton et al. 2015, one sigmoid channel): binary cross-entropy of the
    student's logits against a trained network's probabilities as soft targets."""
    if student_logits.shape != teacher_probability.shape:
        raise ValueError(f"student outputs and teacher probabilities differ in shape: {tuple(student_logits.shape)} "
                         f"vs {tuple(teacher_probability.shape)}")
    return F.binary_cross_entropy_with_logits(student_logits, teacher_probability.detach())


def sigmoid_rampup(step: int, rampup_steps: int, value: float = 1.0) -> float:
    """λ(t) = value·exp(−5 (1 − t/T)²) for t < T, value afterwards (T = ``rampup_steps``)."""
    if rampup_steps < 0 or step < 0:
        raise ValueError("step and rampup_steps must be non-negative")
    if rampup_steps == 0 or step >= rampup_steps:
        return float(value)
    phase = 1.0 - step / rampup_steps
    return float(value * math.exp(-5.0 * phase * phase))


@torch.no_grad()
def ema_update(teacher: nn.Module, student: nn.Module, alpha: float) -> None:
    """θ' ← α θ' + (1 − α) θ for parameters and float buffers (BatchNorm statistics); integer
    buffers (BatchNorm's step counter) are copied."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"EMA decay alpha must be in [0, 1], got {alpha}")
    for t, s in zip(teacher.parameters(), student.parameters()):
        t.mul_(alpha).add_(s.detach(), alpha=1 - alpha)
    for t, s in zip(teacher.buffers(), student.buffers()):
        if t.is_floating_point():
            t.mul_(alpha).add_(s, alpha=1 - alpha)
        else:
            t.copy_(s)


def ema_decay(step: int, alpha_max: float = 0.99) -> float:
    """The mean teacher's decay: min(1 − 1/(t + 1), α_max), a true average early in training."""
    return min(1.0 - 1.0 / (step + 1), alpha_max)
