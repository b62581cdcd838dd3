"""``assent bench needle-planner``: the FCM needle path optimiser against brute force (paper 001, eq. 2).

For ``--configs`` random feasible tissue + needle configurations
(:func:`core.planning.needle_path.sample_feasible_configuration`, ranges in
``CONFIGURATION_RANGES``; seeds from ``--seed``, disjoint from the unit tests' seeds) and three
weight vectors each — the paper's deep and point presets and one random ξ (Dirichlet) — the
fixed-needle optimiser (:func:`plan_fixed`) is timed (median of ``--repeats`` runs after a
warm-up) and compared with the paper's method, a ``--grid`` × ``--grid`` brute-force grid of the
same centre box (:func:`plan_bruteforce`, timed once).

Summary: ``plan_ms_median`` (target ≤ 20), ``bruteforce_ms_median``, ``objective_gap_max_pct``
(100 (J_opt − J_grid)/J_grid, worst plan; negative when the optimiser beats the grid; target ≤ 0.5),
``constraint_violations`` (plans with any Υ > 0 at the returned point, or no plan where the grid
found one; target 0), ``preset_finding_failures`` (configurations where deep does not give the
smaller |d_h − l_io/2| or point the smaller |e_in| + |e_out|), ``sensitivity_fd_max_rel_err``
(eq. 18 / analytic Jacobian against central differences of Φ), and the catalogue mode's time and
gap against a per-needle ``--catalogue-grid`` brute force.
"""

from __future__ import annotations

import time

import numpy as np

from core.bench.common import add_json_argument, median, progress, report


def add_arguments(parser) -> None:
    parser.add_argument("--configs", type=int, default=100, help="random feasible configurations (default 100)")
    parser.add_argument("--seed", type=int, default=3000, help="random seed (default 3000)")
    parser.add_argument("--grid", type=int, default=1001, help="brute-force grid points per axis (default 1001)")
    parser.add_argument("--catalogue-grid", type=int, default=301,
                        help="brute-force grid per axis and needle in catalogue mode (default 301)")
    parser.add_argument("--repeats", type=int, default=5, help="timed optimiser runs per plan (default 5)")
    add_json_argument(parser)


def _ms(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def _fd_rel_err(plan, tissue, h: float = 1e-7) -> float:
    from core.planning.needle_path import suture_parameters
    from core.planning.needle_sensitivity import sensitivity

    J = sensitivity(plan.r_n, tissue).jacobian[:, :3]
    fd = np.zeros_like(J)
    for j in range(3):
        d = np.zeros(4)
        d[j] = h
        fd[:, j] = (suture_parameters(plan.r_n + d, tissue) - suture_parameters(plan.r_n - d, tissue)) / (2 * h)
    big = np.abs(fd) > 1e-3                          # relative error where the entry is not ~0
    return float(np.max(np.abs(J - fd)[big] / np.abs(fd)[big])) if big.any() else 0.0


def run(args) -> int:
    from core.planning.needle_path import (
        DEFAULT_CATALOGUE,
        XI_DEEP,
        XI_POINT,
        constraints,
        plan_bruteforce,
        plan_catalogue,
        plan_fixed,
        sample_feasible_configuration,
    )

    if args.configs < 1 or args.repeats < 1 or args.grid < 11:
        raise SystemExit("assent bench needle-planner: need --configs ≥ 1, --repeats ≥ 1, --grid ≥ 11")
    rng = np.random.default_rng(args.seed)
    plan_ms, bf_ms, gaps, cat_ms, cat_gaps, fd = [], [], [], [], [], []
    violations = finding_failures = 0
    rows = []
    for c in progress(range(args.configs), desc="needle-planner configs", total=args.configs):
        tissue, needle = sample_feasible_configuration(rng)
        xis = {"deep": XI_DEEP, "point": XI_POINT, "random": rng.dirichlet(np.ones(6))}
        plans = {}
        for name, xi in xis.items():
            plan_fixed(tissue, needle, xi)                                          # warm-up
            times = [_ms(lambda: plan_fixed(tissue, needle, xi)) for _ in range(args.repeats)]
            plan = times[-1][0]
            plan_ms += [t for _, t in times]
            bf, t_bf = _ms(lambda: plan_bruteforce(tissue, needle, xi, n=args.grid))
            bf_ms.append(t_bf)
            if not plan.feasible:
                violations += bf.feasible
                continue
            plans[name] = plan
            violations += bool(np.any(constraints(plan.r_n, tissue) > 0))
            gap = 100 * (plan.objective - bf.objective) / bf.objective if bf.feasible else float("-inf")
            gaps.append(gap)
            fd.append(_fd_rel_err(plan, tissue))
            rows.append({"config": c, "xi": name, "J_opt": plan.objective,
                         "J_grid": bf.objective if bf.feasible else None, "gap_pct": gap})
        if "deep" in plans and "point" in plans:
            D, P, half = plans["deep"].r_s, plans["point"].r_s, tissue.l_io / 2
            ok = (abs(D.d_h - half) <= abs(P.d_h - half) + 1e-9
                  and abs(P.e_in) + abs(P.e_out) <= abs(D.e_in) + abs(D.e_out) + 1e-9)
            finding_failures += not ok
        cat, t_cat = _ms(lambda: plan_catalogue(tissue, DEFAULT_CATALOGUE, XI_DEEP))
        cat_ms.append(t_cat)
        bfs = [plan_bruteforce(tissue, nd, XI_DEEP, n=args.catalogue_grid) for nd in DEFAULT_CATALOGUE]
        best = min((b.objective for b in bfs if b.feasible), default=None)
        if cat.feasible and best is not None:
            cat_gaps.append(100 * (cat.objective - best) / best)
            violations += bool(np.any(constraints(cat.r_n, tissue) > 0))
        elif best is not None:
            violations += 1
    summary = {
        "plan_ms_median": median(plan_ms),
        "plan_ms_p95": float(np.percentile(plan_ms, 95)),
        "bruteforce_ms_median": median(bf_ms),
        "objective_gap_max_pct": float(max(gaps)),
        "objective_gap_median_pct": median(gaps),
        "constraint_violations": int(violations),
        "preset_finding_failures": int(finding_failures),
        "sensitivity_fd_max_rel_err": float(max(fd)),
        "catalogue_plan_ms_median": median(cat_ms),
        "catalogue_gap_max_pct": float(max(cat_gaps)) if cat_gaps else float("nan"),
        "configurations": args.configs,
        "plans": len(gaps),
        "bruteforce_grid": args.grid,
    }
    report("needle-planner", summary, {"plans": rows, "catalogue_size": len(DEFAULT_CATALOGUE),
                                       "seed": args.seed, "units": "ms; gaps in percent of J"}, args.json)
    return 0
