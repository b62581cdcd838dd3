"""3D shape of a suture thread from its two pixel sequences (paper 002 §III-C, eq. 4–9, Alg. 1).

Sampling-based sliding pairing (SSP): every key point ``ˡX_φ`` of the left sequence is paired
with ``n_samples`` = 9 points of the right sequence whose (fractional) sequence numbers are drawn
from N(φ̂, 1) (eq. 5), linearly interpolated between pixels, and triangulated
(``cv2.triangulatePoints`` with the rectified pair's ``P_left``/``P_right``) into the candidates
``ᶜX_{φ,i_s}``. A graph over all candidates then picks one chain from the tip's to the far end's
key point by Dijkstra's shortest path (``scipy.sparse.csgraph``) on

    G_O = G_len ⊙ G_pen ⊙ G_clu                                              (9)

* ``G_len`` (eq. 6): Euclidean length between candidates of two different key points, only
  where it is ≤ TS (m); no edge otherwise.
* ``G_pen`` (eq. 7): 1 + exp(|φ − ψ| / scale − 2), φ, ψ in pixels of the sequence, so that at a
  crossing the path does not jump to the other strand that happens to be near in 3D.
* ``G_clu`` (eq. 8): w_clu(φ, i_s)·w_clu(ψ, j_s), with N_clu the number of other candidates within
  Υ = 1.5 mm. The extracted text prints w_clu = s_clu / (−N_clu), which is negative and
  singular at N_clu = 0; the stated intent is that candidates in the dense centre of the cloud
  are preferred, i.e. more neighbours must mean a cheaper node. Assent reads it as
  **w_clu = s_clu / (s_clu + N_clu)** with s_clu = 10: 1 for an isolated candidate, falling
  like 1/N_clu in a dense cluster, positive and finite everywhere.

Where the sampling is centred (φ̂): eq. 5 centres it on the *same* sequence number φ, which
assumes S_l = S_r. Sequences of a thread on a slanted surface differ in length (the disparity
changes along the thread), so the literal same index drifts along the thread by up to
|S_l − S_r| pixels. Assent keeps the sampling of eq. 5 but centres it on the same index *after
aligning the two sequences on the epipolar constraint*: φ̂(φ) is the monotone mapping that
pairs each left pixel with the right pixel on the same row (a dynamic-programming alignment of
the row coordinate v along both sequences, with the proportional mapping φ·S_r/S_l as its prior
where the thread runs along the rows and v says nothing). ``align="index"`` gives the paper's
literal φ̂ = φ. The naive same-index pairing the paper compares against (Table III "w/o") is
:func:`reconstruct_naive`.

The chain Dijkstra returns is one candidate per (visited) key point; with ``cluster_mean`` each is
replaced by the mean of its key point's candidates within Υ of it (the clustering sphere of
eq. 8 used once more, to average out which of the close candidates the path happened to take).
Where the chain's disparity then lies within ``snap_px`` (1 px) of the same-row pairing's at
φ̂ — the chain confirms that pairing — the latter, exact one is taken: eq. 5's ±σ spread,
which the path and the mean only average down, left depth errors of tenths of a mm correlated
along the thread (a slope at the grasp point: the jaw's x-axis up to 18° off on the bench; 7°
with it). Elsewhere (a crossing, a stretch along the rows) the chain's own pairing stays.
Each still carries the
disparity noise of sub-pixel centre lines (≈ 0.15 px, i.e. ≈ 0.4 mm of depth at 100 mm), whose
zig-zag lengthens the thread by several mm. Assent therefore lifts the *left sequence* to 3D
with the chain's disparities denoised (:func:`_lift`): a weighted quadratic d(u, v) over the
image (a resting surface has a smooth disparity field, exactly linear for a plane) plus a
local-linear smoothing of what it leaves along the thread (σ = ``depth_sigma`` px). The output
``ᶜX_suture`` has one point per key point, lateral positions from the left image, depth from
the SSP chain.

Alg. 1 refuses sequences whose lengths differ too much (``|S_l − S_r| > 20`` px in the paper):
:class:`SequenceMismatch` (a ValueError), with a bound that grows with the sequence length.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from scipy.special import ndtri

from core.geometry.camera import StereoCameraModel, triangulate


class SequenceMismatch(ValueError):
    """The left and right sequences are too different to be the same thread (Alg. 1, line 14)."""


@dataclass(frozen=True, kw_only=True)
class SSPConfig:
    """Parameters of Alg. 1 (SI units; sequence numbers in pixels of the sequence)."""

    n_samples: int = 9          #: candidates per key point (paper: 9)
    sigma: float = 1.0          #: std of the sampled sequence number, eq. 5 (px)
    key_step: int = 4           #: left pixels between consecutive key points φ
    TS: float = 0.003           #: longest edge of G_len, eq. 6 (m); retried once at 2·TS if no chain
    scale: float = 8.0          #: index scale of G_pen, eq. 7 (px)
    radius: float = 0.0015      #: Υ, radius of the clustering sphere (m, paper 1.5 mm)
    s_clu: float = 10.0         #: scale of the clustering weight (paper 10)
    max_mismatch: int = 20      #: |S_l − S_r| accepted (px, paper 20) …
    max_mismatch_frac: float = 0.04   #: … or this fraction of min(S_l, S_r), whichever is larger
    sampling: str = "random"    #: "random" draws from N(φ̂, σ²) (eq. 5) or its "quantiles" (deterministic)
    align: str = "epipolar"     #: "epipolar" (see module doc) or "index" (paper's literal φ̂ = φ)
    band: int = 40              #: half-width of the alignment band around the proportional map (px)
    depth_sigma: float = 80.0   #: σ of the residual disparity smoothing along the sequence (px); 0: raw chain
    weight_floor: float = 0.02  #: disparity weight t_v² + floor (a row pins a match by |t_v|)
    surface_degree: int = 2     #: degree of the disparity polynomial d(u, v) under the residual smoothing
    cluster_mean: bool = True   #: replace each chosen candidate by the mean of its key's candidates within Υ
    snap_px: float = 1.0        #: a chain disparity within this of the same-row pairing's takes the
                                #: latter (px); 0: off
    end_keys: int = 5           #: the chain may begin/end on any of this many key points at each end


@dataclass(frozen=True, kw_only=True)
class Thread3D:
    """The reconstructed thread ``ᶜX_suture``: metres, left camera frame, ordered from the tip.

    points: M×3 chain of chosen candidates. key_index: M left sequence numbers (px) they belong
    to. candidates: (K·9)×3 all SSP candidates (NaN where triangulation failed); n_key: K.
    """

    points: np.ndarray
    key_index: np.ndarray
    candidates: np.ndarray | None = None
    n_key: int = 0

    @property
    def length(self) -> float:
        """Length along the chain (m)."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


def _check(left_px: np.ndarray, right_px: np.ndarray, cfg: SSPConfig) -> tuple[np.ndarray, np.ndarray]:
    L = np.asarray(left_px, dtype=float)
    R = np.asarray(right_px, dtype=float)
    for name, X in (("left", L), ("right", R)):
        if X.ndim != 2 or X.shape[1] != 2:
            raise ValueError(f"the {name} sequence must be S×2 pixels (u, v), got shape {X.shape}")
        if len(X) < 2 * cfg.key_step + 2:
            raise ValueError(f"the {name} sequence has only {len(X)} pixels: too short for a thread")
        if not np.all(np.isfinite(X)):
            raise ValueError(f"the {name} sequence has non-finite pixels")
    S_l, S_r = len(L), len(R)
    bound = max(cfg.max_mismatch, int(cfg.max_mismatch_frac * min(S_l, S_r)))
    if abs(S_l - S_r) > bound:
        raise SequenceMismatch(f"the sequences differ too much to be one thread: |S_l − S_r| = "
                               f"|{S_l} − {S_r}| = {abs(S_l - S_r)} px > {bound} px (check the segmentation "
                               f"and the tip)")
    return L, R


def clustering_weight(N_clu: np.ndarray, s_clu: float = 10.0) -> np.ndarray:
    """w_clu = s_clu / (s_clu + N_clu): 1 alone, cheaper the more candidates share the Υ sphere."""
    N_clu = np.asarray(N_clu, dtype=float)
    if np.any(N_clu < 0):
        raise ValueError("neighbour counts cannot be negative")
    return s_clu / (s_clu + N_clu)


def _interp(seq: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pixels at fractional sequence numbers ``t`` (linear interpolation, clamped to the ends)."""
    t = np.clip(t, 0.0, len(seq) - 1.0)
    i = np.minimum(np.floor(t).astype(int), len(seq) - 2)
    f = (t - i)[..., None]
    return seq[i] * (1 - f) + seq[i + 1] * f


def align_sequences(L: np.ndarray, R: np.ndarray, band: int = 40, stride: int = 1) -> np.ndarray:
    """φ̂(φ) at the left numbers φ = 0, stride, 2·stride, … (and S_l − 1): the right sequence
    number on the same row (px, fractional).

    Dynamic programming over a band of ±``band`` px around the proportional map φ·(S_r−1)/(S_l−1):
    cost (v_l(φ) − v_r(ψ))² per pair plus 0.05 px² per pixel by which a step departs from the
    stride, with ψ advancing by 0 … 2·stride between key points, so the mapping is monotone.
    Where the thread runs along the rows v says little and the step cost keeps the mapping
    uniform there. Sub-pixel refinement: where v_r crosses v_l between the neighbours of the
    chosen ψ, the crossing is interpolated.
    """
    S_l, S_r = len(L), len(R)
    phi = np.arange(0, S_l, stride)
    if phi[-1] != S_l - 1:
        phi = np.append(phi, S_l - 1)
    ratio = (S_r - 1) / max(S_l - 1, 1)
    offs = np.arange(-band, band + 1)
    centre = np.round(phi * ratio).astype(int)
    cols = centre[:, None] + offs[None, :]                     # K × B candidate ψ
    valid = (cols >= 0) & (cols < S_r)
    cost = (R[np.clip(cols, 0, S_r - 1), 1] - L[phi, 1:2]) ** 2
    cost[~valid] = np.inf
    B = len(offs)
    K = len(phi)
    acc = np.full((K, B), np.inf)
    back = np.zeros((K, B), dtype=np.int64)
    acc[0] = cost[0] + 0.02 * np.abs(cols[0])                  # start near ψ = 0
    idx = np.arange(B)
    # ψ_i = cols[i, b], ψ_{i−1} = ψ_i − step = cols[i−1, b + shift − step]; the gather indices and
    # step costs depend only on (shift, nominal), a handful of pairs: computed once each, with
    # acc[i − 1] padded by ∞ so that out-of-band predecessors need no mask
    pad = 2 * int(np.max(np.diff(phi), initial=1)) + int(np.max(np.abs(np.diff(centre)), initial=0)) + 1
    prev = np.full(B + 2 * pad, np.inf)
    tables: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for i in range(1, K):
        key = (int(centre[i] - centre[i - 1]), int(phi[i] - phi[i - 1]))
        tab = tables.get(key)
        if tab is None:
            shift, nominal = key
            steps = np.arange(0, 2 * nominal + 1)
            j = idx[None, :] + shift - steps[:, None]              # steps × B
            step_cost = np.broadcast_to((0.05 * np.abs(steps - nominal * ratio))[:, None], j.shape)
            tab = tables[key] = (j + pad, np.ascontiguousarray(step_cost), j)
        jp, step_cost, j = tab
        prev[pad:pad + B] = acc[i - 1]
        cand = prev[jp] + step_cost
        a = np.argmin(cand, axis=0)
        acc[i] = cand[a, idx] + cost[i]
        back[i] = j[a, idx]
    end_cost = acc[-1] + 0.02 * np.abs(cols[-1] - (S_r - 1))   # end near ψ = S_r − 1
    b = int(np.argmin(end_cost))
    psi = np.zeros(K)
    for i in range(K - 1, -1, -1):
        psi[i] = cols[i, b]
        b = int(back[i, b])
    # sub-pixel: interpolate the row crossing within ±1 of ψ
    k = psi.astype(int)
    lo, hi = np.clip(k - 1, 0, S_r - 1), np.clip(k + 1, 0, S_r - 1)
    dv = R[hi, 1] - R[lo, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (L[phi, 1] - R[lo, 1]) / dv
    use = np.isfinite(t) & (np.abs(dv) > 0.5) & (t >= 0) & (t <= 1)
    psi = np.where(use, lo + t * (hi - lo), psi)
    return np.maximum.accumulate(psi)


def ssp_candidates(camera: StereoCameraModel, L: np.ndarray, R: np.ndarray, cfg: SSPConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Key points φ (px), the centres φ̂ of eq. 5's sampling (K, px), the sampled right numbers sp
    (K×9) and candidates ᶜX_{φ,i_s} (K·9×3)."""
    phi = np.arange(0, len(L), cfg.key_step)
    if phi[-1] != len(L) - 1:
        phi = np.append(phi, len(L) - 1)
    if cfg.align == "epipolar":
        centre = align_sequences(L, R, cfg.band, cfg.key_step)
    elif cfg.align == "index":
        centre = phi.astype(float)
    else:
        raise ValueError(f"align must be 'epipolar' or 'index', got {cfg.align!r}")
    if cfg.sampling == "random":
        z = rng.standard_normal((len(phi), cfg.n_samples))
    elif cfg.sampling == "quantiles":
        z = np.broadcast_to(ndtri((np.arange(cfg.n_samples) + 0.5) / cfg.n_samples), (len(phi), cfg.n_samples))
    else:
        raise ValueError(f"sampling must be 'random' or 'quantiles', got {cfg.sampling!r}")
    sp = centre[:, None] + cfg.sigma * z
    sp = np.clip(sp, 0.0, len(R) - 1.0)
    right = _interp(R, sp).reshape(-1, 2)
    left = np.repeat(L[phi], cfg.n_samples, axis=0)
    return phi, centre, sp, triangulate(camera, left, right)


def reconstruct(camera: StereoCameraModel, left_px: np.ndarray, right_px: np.ndarray,
                cfg: SSPConfig | None = None, rng: np.random.Generator | int = 0) -> Thread3D:
    """Alg. 1: SSP candidates, G_O of eq. (9), shortest path from the tip's to the end's key point.

    Where a stretch of candidates is more than TS from the next (a run of poor pairings), the
    graph is rebuilt once with 2·TS before the sequences are refused."""
    cfg = cfg or SSPConfig()
    rng = np.random.default_rng(rng)
    L, R = _check(left_px, right_px, cfg)
    phi, centre, _, X = ssp_candidates(camera, L, R, cfg, rng)
    d_row = L[phi, 0] - _interp(R, centre)[:, 0] if cfg.align == "epipolar" and cfg.snap_px > 0 else None
    try:
        return _shortest_chain(camera, L, phi, X, cfg, d_row)
    except _NoChain:
        try:
            return _shortest_chain(camera, L, phi, X, replace(cfg, TS=2 * cfg.TS), d_row)
        except _NoChain:
            raise ValueError(f"no chain of candidates links the tip to the far end within TS = {2 * cfg.TS * 1e3:.1f} "
                             "mm: the sequences do not describe one continuous thread") from None


class _NoChain(Exception):
    """No admissible chain through the pairing graph."""


def _shortest_chain(camera: StereoCameraModel, L: np.ndarray, phi: np.ndarray, X: np.ndarray,
                    cfg: SSPConfig, d_row: np.ndarray | None = None) -> Thread3D:
    n = cfg.n_samples
    K = len(phi)
    ok = np.isfinite(X).all(axis=1)
    ids = np.flatnonzero(ok)
    Xv = X[ok]
    tree = cKDTree(Xv)
    pairs = tree.query_pairs(max(cfg.TS, cfg.radius), output_type="ndarray")
    a, b = ids[pairs[:, 0]], ids[pairs[:, 1]]
    D = np.linalg.norm(X[a] - X[b], axis=1)
    near = D <= cfg.radius                                        # clustering sphere of radius Υ
    N_clu = (np.bincount(a[near], minlength=len(X)) + np.bincount(b[near], minlength=len(X))).astype(float)
    ka, kb = a // n, b // n
    keep = (ka != kb) & (D <= cfg.TS)                             # eq. 6: ∞ for φ = ψ and beyond TS
    a, b, ka, kb, D = a[keep], b[keep], ka[keep], kb[keep], D[keep]
    pen = 1.0 + np.exp(np.abs(phi[ka] - phi[kb]) / cfg.scale - 2.0)   # eq. 7
    w = clustering_weight(N_clu, cfg.s_clu)                       # eq. 8 (see module doc)
    G = D * pen * w[a] * w[b]                                     # eq. 9
    G = np.maximum(G, 1e-12)
    # the graph is undirected: both directions stored, so Dijkstra needs no symmetrisation
    graph = csr_matrix((np.concatenate([G, G]), (np.concatenate([a, b]), np.concatenate([b, a]))),
                       shape=(len(X), len(X)))
    m = max(1, min(cfg.end_keys, K // 4))     # the chain may start/end on any of the first/last m key points
    sources = np.flatnonzero(ok[: m * n])
    targets = (K - m) * n + np.flatnonzero(ok[(K - m) * n:])
    if len(sources) == 0 or len(targets) == 0:
        raise ValueError("the thread's end points could not be triangulated (check the calibration)")
    dist, pred, _ = dijkstra(graph, directed=True, indices=sources, min_only=True, return_predecessors=True)
    end = int(targets[np.argmin(dist[targets])])
    if not np.isfinite(dist[end]):
        raise _NoChain
    path = [end]
    while pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    path = np.array(path[::-1])
    pts = X[path]
    if cfg.cluster_mean:
        # each chosen candidate → the mean of its key point's candidates within Υ of it
        C = X.reshape(K, n, 3)[path // n]                                    # M × 9 × 3
        near = np.linalg.norm(C - pts[:, None, :], axis=2) <= cfg.radius
        near &= np.isfinite(C).all(axis=2)
        pts = np.nansum(np.where(near[..., None], C, 0.0), axis=1) / near.sum(axis=1, keepdims=True)
    if d_row is not None:
        # the chain confirmed the same-row pairing here: take its exact disparity, without the
        # ±σ spread of eq. 5's samples (which the chain and the cluster mean only average down)
        d = camera.disparity_from_depth(pts[:, 2])
        snap = np.abs(d_row[path // n] - d) <= cfg.snap_px
        pts[snap] = camera.backproject(L[phi[path // n][snap]], camera.depth_from_disparity(d_row[path // n][snap]))
    chain = Thread3D(points=pts, key_index=phi[path // n].astype(float), candidates=X, n_key=K)
    if cfg.depth_sigma <= 0:
        return chain
    return _lift(camera, L, phi, chain, cfg.depth_sigma, cfg.weight_floor, cfg.surface_degree, candidates=X)


def _monomials(uv: np.ndarray, centre: np.ndarray, scale: float, degree: int) -> np.ndarray:
    u, v = ((uv - centre) / scale).T
    cols = [np.ones_like(u)]
    for deg in range(1, degree + 1):
        cols += [u ** (deg - i) * v ** i for i in range(deg + 1)]
    return np.stack(cols, axis=1)


def _local_linear(x_eval: np.ndarray, x: np.ndarray, y: np.ndarray, w: np.ndarray, sigma: float) -> np.ndarray:
    """Local linear regression of y(x) with a Gaussian kernel (extrapolates along the slope at the ends)."""
    dx = x[None, :] - x_eval[:, None]
    Kw = np.exp(-0.5 * (dx / sigma) ** 2) * w[None, :]
    S0, S1, S2 = Kw.sum(axis=1), (Kw * dx).sum(axis=1), (Kw * dx * dx).sum(axis=1)
    T0, T1 = Kw @ y, (Kw * dx) @ y
    det = S0 * S2 - S1 ** 2
    ok = det > 1e-9 * np.maximum(S0, 1e-300) ** 2
    return np.where(ok, (S2 * T0 - S1 * T1) / np.where(ok, det, 1.0), T0 / np.maximum(S0, 1e-300))


def _lift(camera: StereoCameraModel, L: np.ndarray, phi: np.ndarray, chain: Thread3D, sigma: float,
          floor: float = 0.02, degree: int = 2, candidates: np.ndarray | None = None) -> Thread3D:
    """Every key point lifted to 3D with the chain's disparity, denoised along the thread.

    A resting surface seen by a rectified pair has a disparity that is a smooth function of the
    image position (exactly linear in (u, v) for a plane), so the chain's disparities
    d = f_x·b / Z are first fitted by a weighted polynomial d(u, v) of ``degree`` over the
    image; what the polynomial leaves (the surface's finer shape, a strand resting on another)
    is then smoothed along the left sequence by a local linear regression with a Gaussian
    kernel of σ = ``sigma`` px. Each disparity is weighted by how well a row pins its match,
    t_v² + ``floor`` (t the unit tangent of the left sequence: where the thread runs along a row
    its match slides along it, and the disparity comes from the neighbouring stretches).
    One reweighting pass (Tukey, 3 robust σ) keeps wrong pairings out of both fits.
    """
    tang = np.gradient(L, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    k = chain.key_index.astype(int)
    d = camera.disparity_from_depth(chain.points[:, 2])
    w0 = tang[k, 1] ** 2 + floor
    uv = L[k]
    centre = uv.mean(axis=0)
    scale = max(float(np.ptp(uv, axis=0).max()) / 2, 1.0)
    A = _monomials(uv, centre, scale, degree)
    w = w0.copy()
    for _ in range(2):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(A * sw[:, None], d * sw, rcond=None)[0]
        res = d - A @ coef
        res_s = _local_linear(k.astype(float), k.astype(float), res, w, sigma)
        e = res - res_s
        mad = 1.4826 * np.median(np.abs(e) * np.sqrt(w0 / np.median(w0))) + 1e-6
        z = e * np.sqrt(w0 / np.median(w0)) / (3.0 * mad)
        w = w0 * np.clip(1 - z ** 2, 0, None) ** 2
    d_s = _monomials(L[phi], centre, scale, degree) @ coef + _local_linear(phi.astype(float), k.astype(float), res, w, sigma)
    P = camera.backproject(L[phi], camera.depth_from_disparity(d_s))
    return Thread3D(points=P, key_index=phi.astype(float), candidates=candidates, n_key=len(phi))


def reconstruct_naive(camera: StereoCameraModel, left_px: np.ndarray, right_px: np.ndarray,
                      cfg: SSPConfig | None = None) -> Thread3D:
    """The baseline of Table III ("w/o"): key point φ paired with the right pixel of the same number."""
    cfg = cfg or SSPConfig()
    L, R = _check(left_px, right_px, cfg)
    S = min(len(L), len(R))
    phi = np.arange(0, S, cfg.key_step)
    if phi[-1] != S - 1:
        phi = np.append(phi, S - 1)
    X = triangulate(camera, L[phi], R[phi])
    ok = np.isfinite(X).all(axis=1)
    return Thread3D(points=X[ok], key_index=phi[ok].astype(float), n_key=len(phi))
