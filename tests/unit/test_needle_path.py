"""Needle path planner (paper 001 §II-B, eq. 1–3, eq. 18): Φ, Υ, optimiser vs brute force, presets."""

from __future__ import annotations

import numpy as np
import pytest

from core.planning.needle_path import (
    CTX,
    DEFAULT_CATALOGUE,
    XI_DEEP,
    XI_POINT,
    Needle,
    TissueGeometry,
    constraints,
    objective,
    plan_bruteforce,
    plan_catalogue,
    plan_fixed,
    sample_feasible_configuration,
    suture_parameters,
)
from core.planning.needle_sensitivity import eq18, sensitivity

N_CONFIGS = 20
TEST_SEED = 777          # the benchmark uses seed 3000


@pytest.fixture(scope="module")
def configs():
    rng = np.random.default_rng(TEST_SEED)
    out = []
    for _ in range(N_CONFIGS):
        tissue, needle = sample_feasible_configuration(rng)
        out.append((tissue, needle, rng.dirichlet(np.ones(6))))
    return out


@pytest.fixture(scope="module")
def plans(configs):
    return [{name: plan_fixed(t, n, xi) for name, xi in (("deep", XI_DEEP), ("point", XI_POINT), ("random", x))}
            for t, n, x in configs]


def _paper_eq1(s0, l0, d_c, tissue):
    """Eq. 1 as printed (readable terms), for comparison with Φ."""
    g, lio = tissue.gamma, tissue.l_io
    th = (np.pi - g) / 2
    alpha = [np.arcsin(2 * np.sin(g / 2) / d_c * (l0 - np.tan(th) * (lio / 2 + (-1) ** (i + 1) * s0))) for i in (1, 2)]
    a1, a2 = alpha
    e_in = (-d_c / 2 * np.cos(a2 + th) + lio / 2 - s0) / np.cos(th)
    e_out = (-d_c / 2 * np.cos(a1 + th) + lio / 2 + s0) / np.cos(th)
    d_h = abs(-d_c / 2 + l0 - tissue.b * np.sin(th))
    return np.array([np.pi / 2 + a2, e_in, d_h, abs(s0), np.pi / 2 + a1, e_out])


def test_phi_reproduces_printed_eq1(configs, plans):
    for (tissue, needle, _), ps in zip(configs, plans):
        for p in ps.values():
            ours = suture_parameters(p.r_n, tissue)
            ours[3] = abs(ours[3])
            np.testing.assert_allclose(ours, _paper_eq1(p.s0, p.l0, needle.d_c, tissue), rtol=0, atol=1e-12)


def test_path_geometry_matches_phi(configs, plans):
    """Entry/exit on the circle and on their surfaces; β is the tangent-surface angle; arc in tissue."""
    for (tissue, needle, _), ps in zip(configs, plans):
        p = ps["deep"]
        path, th = p.path, tissue.theta
        pts = tissue.points()
        t_i, t_o = np.array([-np.cos(th), np.sin(th), 0]), np.array([np.cos(th), np.sin(th), 0])
        n_i, n_o = np.array([np.sin(th), np.cos(th), 0]), np.array([-np.sin(th), np.cos(th), 0])
        for P in (path.entry, path.exit, path.deepest):
            assert abs(np.linalg.norm(P - path.centre) - needle.r) < 1e-12
        assert abs(n_i @ (path.entry - pts["I_d"])) < 1e-12 and abs(n_o @ (path.exit - pts["O_d"])) < 1e-12
        np.testing.assert_allclose(t_i @ (path.entry - pts["I_d"]), p.r_s.e_in, atol=1e-12)
        np.testing.assert_allclose(t_o @ (path.exit - pts["O_d"]), p.r_s.e_out, atol=1e-12)
        # clockwise tip direction at entry vs the surface pointing away from the wound → β_in
        rad = (path.entry - path.centre) / needle.r
        tangent = np.array([rad[1], -rad[0], 0.0])
        ang = np.arccos(np.clip(tangent @ -t_i, -1, 1))
        np.testing.assert_allclose(ang, p.r_s.beta_in, atol=1e-9)
        # the stitched arc lies under both surfaces; the deepest point is its lowest point
        inner = path.tip_arc[1:-1]
        assert np.all(np.maximum((inner - pts["I_d"]) @ n_i, (inner - pts["O_d"]) @ n_o) < 0)
        assert path.deepest[1] <= path.tip_arc[:, 1].min() + 1e-12
        np.testing.assert_allclose(tissue.y_E - path.deepest[1], p.r_s.d_h, atol=1e-12)
        # at hand-off each instrument has l_g ≥ l_ins of needle outside the tissue
        body = path.needle_points(path.phi_handoff, 400)
        height = np.maximum((body - pts["I_d"]) @ n_i, (body - pts["O_d"]) @ n_o)
        outside = np.sum(height > 0) / 399 * needle.arc_length
        assert outside >= 2 * tissue.l_ins - 2 * needle.arc_length / 399


def test_optimiser_within_half_percent_of_brute_force_and_feasible(configs, plans):
    worst = -np.inf
    for (tissue, needle, xi_r), ps in zip(configs, plans):
        for name, xi in (("deep", XI_DEEP), ("point", XI_POINT), ("random", xi_r)):
            p = ps[name]
            assert p.feasible, p
            assert np.all(constraints(p.r_n, tissue) <= 0)
            np.testing.assert_allclose(objective(p.r_n, tissue, xi), p.objective, rtol=1e-12)
            bf = plan_bruteforce(tissue, needle, xi, n=301)
            gap = 100 * (p.objective - bf.objective) / bf.objective
            worst = max(worst, gap)
    assert worst <= 0.5, f"worst objective gap {worst:.3f} % against a 301×301 grid"


def test_eq18_matches_finite_differences(configs, plans):
    h = 1e-7
    for (tissue, _needle, _), ps in zip(configs, plans):
        for p in ps.values():
            S = sensitivity(p.r_n, tissue)
            np.testing.assert_allclose(eq18(p.r_n, tissue), (S.dbeta_in_dl0, S.dbeta_in_ds0), rtol=1e-12)
            for j in range(3):                                   # s0, l0, d_c
                d = np.zeros(4)
                d[j] = h
                fd = (suture_parameters(p.r_n + d, tissue) - suture_parameters(p.r_n - d, tissue)) / (2 * h)
                big = np.abs(fd) > 1e-3
                np.testing.assert_allclose(S.jacobian[big, j], fd[big], rtol=0.01)
                np.testing.assert_allclose(S.jacobian[~big, j], fd[~big], atol=1e-5)
            assert S.dbeta_in_ds0 == pytest.approx(S.dbeta_in_dl0 * np.tan(tissue.theta), rel=1e-12)
            assert S.dbeta_out_ds0 == pytest.approx(-S.dbeta_out_dl0 * np.tan(tissue.theta), rel=1e-12)


def test_deep_and_point_presets_reproduce_paper_finding(configs, plans):
    for (tissue, _, _), ps in zip(configs, plans):
        D, P, half = ps["deep"].r_s, ps["point"].r_s, tissue.l_io / 2
        assert abs(D.d_h - half) <= abs(P.d_h - half) + 1e-9
        assert abs(P.e_in) + abs(P.e_out) <= abs(D.e_in) + abs(D.e_out) + 1e-9
    # and the trade is real on most configurations, not a tie
    strict = sum(abs(ps["deep"].r_s.d_h - t.l_io / 2) < abs(ps["point"].r_s.d_h - t.l_io / 2) - 1e-4
                 for (t, _, _), ps in zip(configs, plans))
    assert strict >= N_CONFIGS // 2


def test_fixed_ctx_needle_keeps_its_needle():
    tissue = TissueGeometry(gamma=np.radians(160), l_io=12e-3, w_w=4e-3, h_ti=2e-3, l_ins=4e-3)
    p = plan_fixed(tissue, CTX, XI_DEEP)
    assert p.feasible and p.needle == CTX
    assert p.r_n[2] == CTX.d_c and p.r_n[3] == 0.5
    assert abs(p.r_s.d_h - tissue.l_io / 2) < 1e-6 and abs(p.s0) < 1e-6   # deep: depth and symmetry met


def test_catalogue_picks_the_best_needle():
    tissue = TissueGeometry(gamma=np.radians(165), l_io=14e-3, w_w=5e-3, h_ti=1.5e-3, l_ins=4e-3)
    cat = plan_catalogue(tissue, DEFAULT_CATALOGUE, XI_POINT)
    assert cat.feasible and cat.needle in DEFAULT_CATALOGUE
    singles = [plan_fixed(tissue, nd, XI_POINT) for nd in DEFAULT_CATALOGUE]
    best = min(s.objective for s in singles if s.feasible)
    assert cat.objective <= best + 1e-9
    assert np.all(constraints(cat.r_n, tissue) <= 0)


def test_infeasible_inputs_give_a_reason_not_a_path():
    narrow = Needle(d_c=20e-3, a_n=0.5)
    wide = TissueGeometry(gamma=np.pi, l_io=30e-3, w_w=22e-3)
    p = plan_fixed(wide, narrow, XI_DEEP)
    assert not p.feasible and "wound too wide" in p.reason and "wound_span" in p.violated
    assert not hasattr(p, "path")
    # passes the quick checks, but l_ins this long leaves an in-tissue arc (≤ 2.4 mm) too short
    # to span the 3 mm wound: no centre is feasible
    tissue = TissueGeometry(gamma=np.radians(170), l_io=12e-3, w_w=3e-3, h_ti=1e-3, l_ins=14.5e-3)
    p = plan_fixed(tissue, Needle(d_c=20e-3, a_n=0.5), XI_DEEP)
    assert not p.feasible and "grasp_length" in p.violated and "l_ins" in p.reason
    assert not plan_bruteforce(tissue, Needle(d_c=20e-3, a_n=0.5), XI_DEEP, n=301).feasible
    # a catalogue of which nothing fits
    p = plan_catalogue(wide, [narrow, Needle(d_c=21e-3, a_n=0.375)], XI_POINT)
    assert not p.feasible and "no needle of the catalogue fits" in p.reason


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="wound width"):
        TissueGeometry(gamma=np.pi, l_io=5e-3, w_w=6e-3)
    with pytest.raises(ValueError, match="tissue angle"):
        TissueGeometry(gamma=0.2, l_io=10e-3, w_w=3e-3)
    with pytest.raises(ValueError, match="a_n"):
        Needle(d_c=20e-3, a_n=1.5)
    with pytest.raises(ValueError, match="d_c"):
        Needle(d_c=-1.0)
    tissue = TissueGeometry(gamma=np.pi, l_io=10e-3, w_w=3e-3)
    with pytest.raises(ValueError, match="xi"):
        plan_fixed(tissue, CTX, [1, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="xi"):
        plan_fixed(tissue, CTX, [-1, 1, 1, 1, 1, 1])
    with pytest.raises(ValueError, match="empty"):
        plan_catalogue(tissue, [], XI_DEEP)
    with pytest.raises(ValueError, match="undefined"):
        suture_parameters([0.0, 1.0, 20e-3, 0.5], tissue)      # centre 1 m above the tissue


def test_thin_feasible_sliver_is_found():
    """l_ins = 14 mm leaves feasible centres only in a thin sliver around s0 = 0; the coarse grid
    misses it, the violation phase finds it, and the result matches a 301×301 brute force."""
    tissue = TissueGeometry(gamma=np.radians(170), l_io=12e-3, w_w=3e-3, h_ti=1e-3, l_ins=14e-3)
    needle = Needle(d_c=20e-3, a_n=0.5)
    p, bf = plan_fixed(tissue, needle, XI_DEEP), plan_bruteforce(tissue, needle, XI_DEEP, n=301)
    assert p.feasible and bf.feasible
    assert np.all(constraints(p.r_n, tissue) <= 0)
    assert p.objective <= bf.objective * 1.005


def test_valley_tissue():
    """γ > π (concave tissue): the same model with θ < 0; plans stay feasible and match brute force."""
    tissue = TissueGeometry(gamma=np.radians(195), l_io=12e-3, w_w=4e-3, h_ti=2e-3, l_ins=4e-3)
    assert tissue.y_E < 0
    for xi in (XI_DEEP, XI_POINT):
        p = plan_fixed(tissue, CTX, xi)
        bf = plan_bruteforce(tissue, CTX, xi, n=301)
        assert p.feasible and np.all(constraints(p.r_n, tissue) <= 0)
        assert p.objective <= bf.objective * 1.005
