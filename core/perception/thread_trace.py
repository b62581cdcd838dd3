"""The ordered pixel sequence of a suture thread from a click near its cut tip (paper 002 §III-C, eq. 4).

Paper 002 obtains ``ˡX_{1∼S_l}`` and ``ʳX_{1∼S_r}`` with the search of its ref. [29]; Assent reads
the sequence off the mask's skeleton:

1. skeletonise the mask (scikit-image) and build the 8-connected pixel graph, dropping diagonal
   links that duplicate a 4-connected two-step path (so staircases are not junctions); a mask
   broken into dashes (a 1–2 px thread at the resolution limit) is first cut at sharp corners
   (two strands of a crossing left touching) and its dashes joined where two ends face each other
   across a short gap with nothing else near it (:func:`_link_dashes`); a closed cycle of skeleton
   (a loop whose crossing the mask split into two bends) is cut at its sharpest bend;
2. cut the graph into *branches* between end points and junctions; junction pixels closer than
   ``merge_px`` (the two Y-junctions a shallow crossing leaves) are one junction; short spurs
   are pruned;
3. make crossings the mask broke beside their junction whole again (a three-arm junction and a
   loose end heading for it within ``cross_gap_px``, or four loose ends about one point: one
   junction of four arms), so a loop is not skipped;
4. walk from the end point nearest the click (if that walk covers under ``min_walk_px`` — a
   fragment of a thread broken near its tip — from whichever end within ``max_click_px`` walks
   farthest), and at every junction leave along the unused
   branch whose direction continues the incoming one best (a crossing is passed straight
   through, so the sequence visits it twice; the last unused arm of a crossing is taken whatever
   the turn, the way out of a tight loop); at a dead end, jump a gap of up to ``max_gap_px``
   to a branch end that continues the direction (a segmentation that broke the thread) or, when
   no end does, into a branch, split there (a crossing where both strands broke on one side and
   joined on the other: of that bend's two arms, the walk takes the one the better pairing of the
   two loose ends with the two arms gives it); failing both, up to ``long_gap_px`` to a branch
   end straight on, within ``long_gap_turn`` (a strand lost where it crosses a dark vessel); back
   at a crossing it passed before, to the one unused end there whatever the turn (a tight loop's
   way out, broken);
5. resample the walked polyline at ``step_px`` (1 px) arc length, smooth it along the sequence
   (Gaussian, ``smooth_px``), move every point across the thread to the centroid of the
   (bilinearly sampled) mask for a sub-pixel centre line (away from junctions), and extend both
   ends to where the mask ends, less its half width (the skeleton stops short of the ends).

Pixels are (u, v) floats, u to the right, v down, tip first. The right image has no click: its
tip is the skeleton end point on (nearly) the same row as the left tip with a plausible
disparity whose first branch points the same way (:func:`trace_stereo`). When the two sequences
then disagree in length, the masks are read again other ways and the longest pair that agrees is
kept (:func:`trace_stereo`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import ndimage
from skimage.morphology import remove_small_holes, skeletonize

from core.geometry.polyline import resample

_OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass(frozen=True, kw_only=True)
class ThreadTrace:
    """One image's thread sequence ``X_{1∼S}`` (eq. 4).

    pixels: S×2 (u, v) px, tip first, about ``step_px`` apart along the thread.
    tip: (u, v) px of the skeleton end point the walk started from.
    junction_indices: indices into ``pixels`` where the walk passed a junction (crossings
        appear twice, once per strand).
    n_gaps: gaps bridged at dead ends, or joined in the mask (a thread segmented in dashes), on the way.
    """

    pixels: np.ndarray
    tip: np.ndarray
    junction_indices: np.ndarray
    n_gaps: int

    @property
    def S(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def length_px(self) -> float:
        return float(np.linalg.norm(np.diff(self.pixels, axis=0), axis=1).sum())


@dataclass(frozen=True, kw_only=True)
class TraceConfig:
    """Tracing parameters (pixels, radians)."""

    max_click_px: float = 15.0   #: skeleton end point must lie this close to the click
    min_walk_px: int = 20        #: a shorter walk from the nearest end is a fragment: other ends near the click are tried
    spur_px: float = 6.0         #: end branches shorter than this (beyond 2× local width) are spurs
    merge_px: float = 12.0       #: junctions joined by a branch shorter than this are one crossing
    dir_px: int = 10             #: pixels used for a branch's direction at a junction
    max_turn: float = np.deg2rad(70.0)   #: sharpest turn accepted at a junction
    max_gap_px: float = 40.0     #: largest break bridged at a dead end (px)
    max_gap_turn: float = np.deg2rad(55.0)
    long_gap_px: float = 80.0    #: a longer break (px) is bridged only to a branch end straight on:
    long_gap_turn: float = np.deg2rad(20.0)  #: gap and onward direction within this of the walk's direction
    cross_gap_px: float = 20.0   #: a loose end this close to a three-arm junction, heading for it, is its
                                 #: broken fourth arm (11–19 px on the bench's U-Net masks)
    max_hole_px: int = 12        #: holes in the mask up to this area (px) are filled first
    link_px: float = 14.0        #: skeleton ends of two pieces this close that face each other are joined
                                 #: in the mask before tracing (a thread segmented in dashes); 0: off
    link_turn: float = np.deg2rad(40.0)  #: each end's direction within this of the gap between them
    link_rounds: int = 3         #: joining passes (a dash too short for a direction joins once a neighbour has)
    corner_px: int = 4           #: a broken mask's skeleton turning by more than corner_turn over ±corner_px …
    corner_turn: float = np.deg2rad(70.0)  #: … is cut there (two strands of a crossing touching: a V)
    corner_min_ends: int = 8     #: … when its skeleton has this many ends or more (a mask broken into dashes)
    step_px: float = 1.0         #: resampling step along the sequence
    smooth_px: float = 2.0       #: Gaussian σ of the smoothing along the sequence (in steps)
    refine: bool = True          #: move each point to the mask's centroid across the thread
    refine_along_px: int = 3     #: half length of the centroid window along the thread


# ----------------------------------------------------------------------------- skeleton graph

@dataclass
class _Branch:
    a: int                 # node id at the start
    b: int                 # node id at the end
    pts: np.ndarray        # K×2 (row, col), from node a to node b
    used: bool = False


def _pixel_neighbours(sk: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Skeleton pixels (N×2 row, col), their N×8 neighbour indices (−1: none) and the index map;
    a diagonal link that duplicates a 4-connected two-step path is dropped (so staircases are not
    junctions)."""
    rc = np.argwhere(sk)
    H, W = sk.shape
    index = -np.ones((H + 2, W + 2), dtype=np.int64)
    index[rc[:, 0] + 1, rc[:, 1] + 1] = np.arange(len(rc))
    pad = np.zeros((H + 2, W + 2), dtype=bool)
    pad[1:-1, 1:-1] = sk
    r, c = rc[:, 0] + 1, rc[:, 1] + 1
    nb = np.full((len(rc), 8), -1, dtype=np.int64)
    for k, (dr, dc) in enumerate(_OFFSETS):
        present = pad[r + dr, c + dc]
        if dr != 0 and dc != 0:  # a diagonal that duplicates a 4-connected two-step path is dropped
            present &= ~(pad[r + dr, c] | pad[r, c + dc])
        nb[present, k] = index[r[present] + dr, c[present] + dc]
    return rc, nb, index


def _pixel_graph(sk: np.ndarray) -> tuple[np.ndarray, list[list[int]], np.ndarray]:
    """Skeleton pixels (N×2 row, col), their neighbour lists, and the index map."""
    rc, nb, index = _pixel_neighbours(sk)
    nbrs = [[x for x in row if x >= 0] for row in nb.tolist()]
    return rc, nbrs, index


def _branches(sk: np.ndarray, merge_px: float) -> tuple[np.ndarray, list[_Branch], np.ndarray, np.ndarray]:
    """Cut the skeleton into branches; returns pixels, branches, node id per pixel, degree."""
    rc, nbrs, _ = _pixel_graph(sk)
    deg = np.array([len(n) for n in nbrs])
    node = -np.ones(len(rc), dtype=np.int64)
    junction = np.zeros(sk.shape, dtype=bool)
    jmask = deg >= 3
    junction[rc[jmask, 0], rc[jmask, 1]] = True
    lab, n_j = ndimage.label(junction, structure=np.ones((3, 3)))
    node[jmask] = lab[rc[jmask, 0], rc[jmask, 1]] - 1
    ends = np.flatnonzero(deg <= 1)
    node[ends] = n_j + np.arange(len(ends))
    n_nodes = n_j + len(ends)

    branches: list[_Branch] = []
    seen: set[tuple[int, int]] = set()
    for p in np.flatnonzero(node >= 0):
        for q in nbrs[p]:
            if node[q] >= 0 and node[q] == node[p]:
                continue
            if (p, q) in seen:
                continue
            path = [p, q]
            prev, cur = p, q
            while node[cur] < 0:
                nxt = [x for x in nbrs[cur] if x != prev]
                if not nxt:
                    break
                prev, cur = cur, nxt[0]
                path.append(cur)
            seen.add((path[-1], path[-2]))
            seen.add((p, q))
            if node[cur] < 0:   # ran off a loose end (cannot happen with deg≤1 as nodes)
                continue
            branches.append(_Branch(a=int(node[p]), b=int(node[cur]), pts=rc[path]))

    # merge junctions joined by a short branch (a crossing seen as two Y-junctions)
    parent = list(range(n_nodes))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    keep = []
    for br in branches:
        if br.a < n_j and br.b < n_j and br.a != br.b and len(br.pts) <= merge_px:
            parent[find(br.a)] = find(br.b)
        else:
            keep.append(br)
    for br in keep:
        br.a, br.b = find(br.a), find(br.b)
    node_of = np.array([find(int(x)) if x >= 0 else -1 for x in node])
    return rc, keep, node_of, deg


def _direction(pts: np.ndarray, k: int, skip: int = 3) -> np.ndarray:
    """Unit direction leaving the start of ``pts`` (row, col), from pixel ``skip`` to ``skip + k``
    (the skeleton bends toward a junction over its first few pixels, so those are skipped)."""
    n = len(pts) - 1
    if n < 1:
        return np.zeros(2)
    a, b = min(skip, n // 3), min(skip + k, n)
    d = pts[b].astype(float) - pts[a]
    nd = np.linalg.norm(d)
    return d / nd if nd > 0 else np.zeros(2)


def _pairings(items: list[int]):
    """All perfect matchings of an even list (3 for four arms, 15 for six)."""
    if not items:
        yield []
        return
    a, rest = items[0], items[1:]
    for i, b in enumerate(rest):
        for m in _pairings(rest[:i] + rest[i + 1:]):
            yield [(a, b)] + m


def _clean(mask: np.ndarray, cfg: TraceConfig) -> np.ndarray:
    """Fill pinholes (≤ ``max_hole_px`` px) a ragged segmentation leaves: each would be a loop in
    the skeleton. The loops a thread makes with itself enclose far more."""
    return remove_small_holes(mask, max_size=cfg.max_hole_px) if cfg.max_hole_px > 0 else mask


def _half_width(mask: np.ndarray) -> np.ndarray:
    """Distance of every mask pixel to the background (px): the local half width on the skeleton."""
    return cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)


def _end_directions(sk: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The skeleton's end pixels (N×2 row, col), the unit direction pointing out of each end (from
    the pixel up to ``k`` steps inside its piece; zero for a lone pixel) and the number of steps
    actually walked (a dash shorter than ``k`` has fewer)."""
    rc, nb, _ = _pixel_neighbours(sk)
    ends = np.flatnonzero((nb >= 0).sum(axis=1) <= 1)
    dirs = np.zeros((len(ends), 2))
    walked = np.zeros(len(ends), dtype=int)
    for e, i in enumerate(ends):
        prev, cur, steps = -1, int(i), 0
        while steps < k:
            row = nb[cur]
            nxt = row[(row >= 0) & (row != prev)]
            if len(nxt) != 1:
                break
            prev, cur = cur, int(nxt[0])
            steps += 1
        v = (rc[i] - rc[cur]).astype(float)
        n = np.linalg.norm(v)
        if n > 0:
            dirs[e] = v / n
        walked[e] = steps
    return rc[ends], dirs, walked


def _cut_corners(mask: np.ndarray, sk: np.ndarray, cfg: TraceConfig) -> tuple[np.ndarray, bool]:
    """Cut the mask at the skeleton's sharp corners: a thread bends smoothly (its tightest loops
    turn by under ~50° over ±``corner_px`` px at 150 mm), so a piece that turns by more than
    ``corner_turn`` is two strands of a crossing that the segmentation broke apart on one side and
    left touching on the other (a V). Cut there, it gives the crossing its four loose ends back."""
    k = cfg.corner_px
    _, branches, _, _ = _branches(sk, cfg.merge_px)
    dist = None
    cut = False
    out = mask
    c_max = np.cos(cfg.corner_turn)
    for br in branches:
        pts = br.pts.astype(float)
        if len(pts) < 2 * k + 1:
            continue
        a = pts[k:-k] - pts[:-2 * k]
        b = pts[2 * k:] - pts[k:-k]
        c = (a * b).sum(axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-9)
        sharp = np.flatnonzero(c < c_max)
        if len(sharp) == 0:
            continue
        if dist is None:
            dist = _half_width(mask)
            out = mask.astype(np.uint8)
        # one cut per run of sharp pixels, at its sharpest
        runs = np.split(sharp, np.flatnonzero(np.diff(sharp) > 1) + 1)
        for run in runs:
            i = int(run[np.argmin(c[run])]) + k
            r, q = int(pts[i, 0]), int(pts[i, 1])
            cv2.circle(out, (q, r), int(np.ceil(dist[r, q])) + 1, 0, -1)
            cut = True
    return (out.astype(bool) if cut else mask), cut


def _open_cycles(mask: np.ndarray, sk: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A thread has two ends, so a piece of skeleton that is a closed cycle (no end, no junction)
    is a loop whose crossing the mask joined into a bend on one side and broke on the other (the
    strands of an X split into two Vs, one of them closing the loop). Each such cycle is cut where
    it turns most sharply over ±``k`` px (that bend), giving the crossing its loose ends back;
    returns the mask and its skeleton (unchanged when there is no cycle)."""
    rc, nb, _ = _pixel_neighbours(sk)
    if len(rc) == 0:
        return mask, sk
    deg = (nb >= 0).sum(axis=1)
    n, lab = cv2.connectedComponents(sk.astype(np.uint8), connectivity=8)
    comp = lab[rc[:, 0], rc[:, 1]]
    bad = np.bincount(comp[deg != 2], minlength=n) > 0
    cycles = [c for c in range(1, n) if not bad[c] and np.count_nonzero(comp == c) >= 2 * k + 3]
    if not cycles:
        return mask, sk
    out = mask.astype(np.uint8)
    dist = _half_width(mask)
    for c in cycles:
        start = int(np.flatnonzero(comp == c)[0])
        order, prev, cur = [start], -1, start
        while True:                                   # walk once round the cycle
            row = nb[cur]
            nxt = [int(x) for x in row[row >= 0] if x != prev]
            if not nxt or nxt[0] == start:
                break
            prev, cur = cur, nxt[0]
            order.append(cur)
        pts = rc[order].astype(float)
        a = pts - np.roll(pts, k, axis=0)
        b = np.roll(pts, -k, axis=0) - pts
        cosang = (a * b).sum(axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-9)
        r, q = rc[order[int(np.argmin(cosang))]]
        cv2.circle(out, (int(q), int(r)), int(np.ceil(dist[r, q])) + 1, 0, -1)
    out = out.astype(bool)
    return out, skeletonize(out)


def _link_dashes(mask: np.ndarray, sk: np.ndarray, cfg: TraceConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Join the pieces of a thread segmented in dashes (a 1–2 px thread at the resolution limit),
    in the mask, before it is traced; returns the mask, its skeleton (``sk`` as it was when
    nothing is joined) and the joins' midpoints (K×2 row, col). First a mask broken into dashes
    (``corner_min_ends`` skeleton ends or more) is cut at sharp corners
    (:func:`_cut_corners`). Then skeleton ends of two different pieces within ``link_px`` whose
    outward directions both lie within ``link_turn`` of the gap between them are joined by a line
    as wide as the mask there, best pairs (d / (cos·cos)², each end once) first. An end whose piece
    is too short for a direction (under 3 px) is joined only to an end that points at it; a gap
    with a third piece near it (a crossing, a vessel) is left to the walk's crossing rules.
    Repeated ``link_rounds`` times, as joined pieces give their short neighbours a direction. Ends
    of one piece are never joined (that would close a loop)."""
    joins: list[np.ndarray] = []
    if cfg.link_px <= 0:
        return mask, sk, np.zeros((0, 2))
    from scipy.spatial import cKDTree

    c_min = np.cos(cfg.link_turn)
    out = mask
    for rnd in range(cfg.link_rounds):
        ends, dirs, walked = _end_directions(sk, cfg.dir_px)
        if len(ends) <= 2:
            break
        if rnd == 0 and cfg.corner_turn < np.pi and len(ends) >= cfg.corner_min_ends:
            out, cut = _cut_corners(out, sk, cfg)
            if cut:
                sk = skeletonize(out)
                ends, dirs, walked = _end_directions(sk, cfg.dir_px)
        _, piece = cv2.connectedComponents(sk.astype(np.uint8), connectivity=8)
        pid = piece[ends[:, 0], ends[:, 1]]
        known = walked >= 3
        pairs = cKDTree(ends).query_pairs(cfg.link_px, output_type="ndarray")
        sk_rc = np.argwhere(sk)
        sk_tree = cKDTree(sk_rc)
        scored = []
        for i, j in pairs:
            if pid[i] == pid[j] or not (known[i] or known[j]):
                continue
            g = (ends[j] - ends[i]).astype(float)
            d = float(np.hypot(*g))
            ci = float(dirs[i] @ g) / d if known[i] else 1.0
            cj = float(dirs[j] @ -g) / d if known[j] else 1.0
            if ci < c_min or cj < c_min:
                continue
            # a third piece near the gap: a crossing (or a vessel) — left to the walk's crossing rules
            mid = 0.5 * (ends[i] + ends[j])
            near = sk_rc[sk_tree.query_ball_point(mid, max(0.5 * d + 3.0, 5.0))]
            if np.any((piece[near[:, 0], near[:, 1]] != pid[i]) & (piece[near[:, 0], near[:, 1]] != pid[j])):
                continue
            scored.append((d / (ci * cj) ** 2, int(i), int(j)))
        if not scored:
            break
        dist = cv2.distanceTransform(out.astype(np.uint8), cv2.DIST_L2, 3)
        used: set[int] = set()
        canvas = out.astype(np.uint8)
        for _, i, j in sorted(scored):
            if i in used or j in used:
                continue
            used.update((i, j))
            joins.append(0.5 * (ends[i] + ends[j]))
            w = max(int(round(2 * min(dist[tuple(ends[i])], dist[tuple(ends[j])]) - 1)), 1)
            cv2.line(canvas, (int(ends[i, 1]), int(ends[i, 0])), (int(ends[j, 1]), int(ends[j, 0])), 1, w)
        out = _clean(canvas.astype(bool), cfg)
        sk = skeletonize(out)
    return out, sk, np.array(joins, dtype=float).reshape(-1, 2)


def _prune(dist: np.ndarray, sk: np.ndarray, cfg: TraceConfig):
    """Remove spurs: end branches ending at a junction and shorter than max(spur_px, 2× width).

    Returns the pruned skeleton and its branch graph (:func:`_branches`)."""
    for _ in range(3):
        graph = _branches(sk, cfg.merge_px)
        branches = graph[1]
        ends: dict[int, list[_Branch]] = {}
        for br in branches:
            ends.setdefault(br.a, []).append(br)
            ends.setdefault(br.b, []).append(br)
        changed = False
        for br in branches:
            for end_node, junction_node, pts in ((br.a, br.b, br.pts), (br.b, br.a, br.pts[::-1])):
                if len(ends.get(end_node, [])) != 1 or len(ends.get(junction_node, [])) < 3:
                    continue
                limit = max(cfg.spur_px, 2.0 * dist[tuple(pts[-1])])
                if len(pts) > limit:
                    continue
                sk[pts[:-1, 0], pts[:-1, 1]] = False
                changed = True
        if not changed:
            return sk, graph
        sk = skeletonize(sk)
    return sk, _branches(sk, cfg.merge_px)


# ----------------------------------------------------------------------------- the walk

def _walk(branches: list[_Branch], start_node: int, cfg: TraceConfig) -> tuple[list[np.ndarray], list[int], int]:
    """Follow branches from an end node; returns the pieces (row, col), junction piece ids, gaps.

    At a junction with an even number of arms (a crossing: four arms, or six where three strands
    meet) the arms are paired once, by the matching whose pairs continue each other best (sum of
    −cos between outgoing directions); a walk entering by one arm leaves by its partner. At odd
    junctions the unused arm that best continues the incoming direction is taken.
    """
    branches = [_Branch(a=b.a, b=b.b, pts=b.pts) for b in branches]   # the joins below re-label copies
    incident: dict[int, list[tuple[_Branch, bool]]] = {}
    for br in branches:
        incident.setdefault(br.a, []).append((br, False))
        incident.setdefault(br.b, []).append((br, True))
    out_dir = {}
    for arms in incident.values():
        for b, r in arms:
            out_dir[id(b), r] = _direction(b.pts[::-1] if r else b.pts, cfg.dir_px)
    _join_broken_crossings(incident, out_dir, start_node, cfg)
    partner: dict[tuple[int, bool], tuple[_Branch, bool]] = {}
    for arms in incident.values():
        if len(arms) < 4 or len(arms) % 2 or len(arms) > 8:
            continue
        best, best_score = None, -np.inf
        for m in _pairings(list(range(len(arms)))):
            score = sum(-float(out_dir[id(arms[i][0]), arms[i][1]] @ out_dir[id(arms[j][0]), arms[j][1]]) for i, j in m)
            if score > best_score:
                best, best_score = m, score
        for i, j in best:
            partner[id(arms[i][0]), arms[i][1]] = arms[j]
            partner[id(arms[j][0]), arms[j][1]] = arms[i]
    first = incident.get(start_node, [])
    if len(first) != 1:
        raise ValueError("the clicked end point is not the end of a single thread branch")
    br, rev = first[0]
    pieces, junction_pieces, gaps, retired = [], [], 0, []
    while True:
        br.used = True
        pts = br.pts[::-1] if rev else br.pts
        pieces.append(pts)
        here = br.a if rev else br.b
        arriving = (id(br), not rev)        # the arm of ``here`` we arrived by
        incoming = -out_dir.get(arriving, -_direction(pts[::-1], cfg.dir_px))
        nxt = partner.get(arriving)
        # the crossing's partner arm, if the turn is plausible — or whatever the turn when it is the
        # last unused arm there (the way out of a tight loop, whose chord directions bend its arms)
        if nxt is not None and not nxt[0].used and (
                float(incoming @ out_dir[id(nxt[0]), nxt[1]]) > np.cos(cfg.max_turn)
                or all(b.used for b, _ in incident[here] if b is not nxt[0])):
            junction_pieces.append(len(pieces))
            br, rev = nxt
            continue
        options = [(b, r) for b, r in incident.get(here, []) if not b.used]
        best, best_cos = None, np.cos(cfg.max_turn)
        for b, r in options:
            c = float(incoming @ out_dir[id(b), r])
            if c > best_cos:
                best, best_cos = (b, r), c
        if best is not None:
            junction_pieces.append(len(pieces))
            br, rev = best
            continue
        # a dead end: bridge a short gap to a branch that continues the direction — at one of its
        # ends, or inside it (a crossing where this strand broke and the other did not: the
        # landing pixel then splits that branch into two arms of a new node)
        landing = _gap_landing(branches, pts[-1].astype(float), incoming, cfg)
        if landing is None:
            landing = _loop_exit(branches, pieces, pts[-1].astype(float), cfg)
        if landing is None:
            return pieces, junction_pieces, gaps
        b, k, r = landing
        if 0 < k < len(b.pts) - 1:
            r = _resolve_broken_crossing(b, k, r, incoming, pts[-1], incident, cfg)
            head, rest = _split(b, k, max(incident) + 1, incident, out_dir, partner, cfg)
            branches.remove(b)
            branches += [head, rest]
            retired.append(b)          # its id() stays taken: out_dir / partner are keyed by id
            b, r = (head, True) if r else (rest, False)
        gaps += 1
        junction_pieces.append(len(pieces))
        br, rev = b, r


_THERE_PX = 4.0   #: an end this close to a point is at it, whichever way it heads


def _join_broken_crossings(incident: dict, out_dir: dict, start_node: int, cfg: TraceConfig) -> None:
    """Make crossings whose mask broke near them whole again, in place, so the crossing pairing
    applies (walked as they are, the thread skips a strand: a loop lost).

    Both strands broken: four loose ends within ``cross_gap_px`` of each other and of their
    centroid, each heading for it, become the arms of one new junction. One strand broken: a
    three-arm junction and, ``cross_gap_px`` away or less, a loose end whose strand heads for it;
    that end (the nearest; never ``start_node``, the tip; never one of two ends that face each
    other best, a plain break the walk bridges) becomes the junction's fourth arm. A branch is
    joined by re-labelling its end node."""
    c_min = np.cos(cfg.max_gap_turn)

    def arm_px(b: _Branch, r: bool) -> np.ndarray:
        """The pixel where arm (b, r) meets its node."""
        return (b.pts[-1] if r else b.pts[0]).astype(float)

    def end_px(n: int) -> np.ndarray:
        return arm_px(*incident[n][0])

    def heads_for(n: int, centre) -> bool:
        gap = centre - end_px(n)
        d = float(np.hypot(*gap))
        b, r = incident[n][0]
        return d < _THERE_PX or float(-out_dir[id(b), r] @ gap) / d >= c_min

    def attach(n: int, node: int) -> None:
        b, r = incident.pop(n)[0]
        if r:
            b.b = node
        else:
            b.a = node
        incident.setdefault(node, []).append((b, r))

    def loose() -> list[int]:
        return [n for n, arms in incident.items() if len(arms) == 1 and n != start_node]

    # a crossing where all four arms broke: four loose ends about one point, each heading for it
    for n in loose():
        if n not in incident:
            continue
        group = [m for m in loose() if np.hypot(*(end_px(m) - end_px(n))) <= cfg.cross_gap_px]
        if len(group) < 4 or len(group) > 8:
            continue
        # exactly four: those; more (the dash ends of a thread segmented in dashes near its
        # crossing): the tightest four of different branches with n among them that qualify
        best, best_spread = None, np.inf
        for four in ([group] if len(group) == 4 else
                     [[n, *c] for c in itertools.combinations([m for m in group if m != n], 3)]):
            if len(four) == 4 and len(group) > 4 and len({id(incident[m][0][0]) for m in four}) < 4:
                continue
            centre = np.mean([end_px(m) for m in four], axis=0)
            spread = max(np.hypot(*(end_px(m) - centre)) for m in four)
            if spread <= cfg.cross_gap_px and spread < best_spread and all(heads_for(m, centre) for m in four):
                best, best_spread = four, spread
        if best is not None:
            node = max(incident) + 1
            for m in best:
                attach(m, node)
    # one strand broken at the crossing; a loose end facing another one (the two sides of a
    # plain break, which the walk bridges) is not that strand
    def facing(n: int, m: int) -> float:
        """d / (cos_n·cos_m)² of two loose ends that head for each other (inf if they do not)."""
        gap = end_px(m) - end_px(n)
        d = float(np.hypot(*gap))
        if m == n or d > cfg.cross_gap_px:
            return np.inf
        if d < _THERE_PX:
            return d
        (bn, rn), (bm, rm) = incident[n][0], incident[m][0]
        cn, cm = float(-out_dir[id(bn), rn] @ gap) / d, float(out_dir[id(bm), rm] @ gap) / d
        return d / (cn * cm) ** 2 if min(cn, cm) >= c_min else np.inf

    ends = loose()
    best_facing = {n: min(ends, key=lambda m: facing(n, m)) for n in ends}
    plain = {n for n in ends if np.isfinite(facing(n, best_facing[n])) and best_facing[best_facing[n]] == n}
    for node in [n for n, arms in incident.items() if len(arms) == 3]:
        centre = np.mean([arm_px(b, r) for b, r in incident[node]], axis=0)
        near = [(float(np.hypot(*(centre - end_px(n)))), n) for n in loose() if n not in plain]
        near = sorted((d, n) for d, n in near if d <= cfg.cross_gap_px and heads_for(n, centre))
        if near:
            attach(near[0][1], node)


def _gap_landing(branches: list[_Branch], tail: np.ndarray, incoming: np.ndarray,
                 cfg: TraceConfig) -> tuple[_Branch, int, bool] | None:
    """Where a walk that dead-ends at ``tail`` (row, col) going ``incoming`` goes on: pixel ``k``
    of an unused branch within ``max_gap_px``, whose gap and onward direction (forward along the
    branch, or backward when the flag is set) both lie within ``max_gap_turn`` of ``incoming``,
    nearest and straightest first (score d / (cos_gap·cos_dir)²). Branch ends are tried first;
    only when none qualifies, pixels inside branches; then, up to ``long_gap_px``, branch ends
    straight on (gap and onward direction within ``long_gap_turn``: a strand the mask lost where it
    crosses a dark vessel). None when nothing qualifies."""
    for interior, reach, turn in ((False, cfg.max_gap_px, cfg.max_gap_turn), (True, cfg.max_gap_px, cfg.max_gap_turn),
                                  (False, cfg.long_gap_px, cfg.long_gap_turn)):
        c_min = np.cos(turn)
        best, best_score = None, np.inf
        for b in branches:
            if b.used:
                continue
            d_all = np.hypot(*(b.pts - tail).T)
            ok = (d_all >= 1.0) & (d_all <= reach)
            ends = np.zeros(len(ok), bool)
            ends[[0, -1]] = True
            for k in np.flatnonzero(ok & (~ends if interior else ends)):
                c_gap = float(incoming @ (b.pts[k] - tail)) / d_all[k]
                if c_gap < c_min:
                    continue
                for r in (False, True):
                    onward = b.pts[k::-1] if r else b.pts[k:]
                    if len(onward) < 2:
                        continue
                    c_dir = float(incoming @ _direction(onward, cfg.dir_px))
                    if c_dir < c_min:
                        continue
                    score = d_all[k] / (c_gap * c_dir) ** 2
                    if score < best_score:
                        best, best_score = (b, int(k), r), score
        if best is not None:
            return best
    return None


def _loop_exit(branches: list[_Branch], pieces: list[np.ndarray], tail: np.ndarray, cfg: TraceConfig
               ) -> tuple[_Branch, int, bool] | None:
    """A dead end back at a crossing the walk has passed before (earlier pieces within
    ``cross_gap_px``), whose strand broke there: a tight loop's way out, which turns more than
    any bridge allows. Its one unused branch end within ``cross_gap_px`` is taken whatever the
    turn (as the last unused arm of a whole crossing is); with none, or several, the walk stops."""
    earlier = np.concatenate(pieces[:-1]) if len(pieces) > 1 else np.zeros((0, 2))
    if len(earlier) == 0 or np.min(np.hypot(*(earlier - tail).T)) > cfg.cross_gap_px:
        return None
    found = []
    for b in branches:
        if b.used:
            continue
        for k, r in ((0, False), (len(b.pts) - 1, True)):
            if np.hypot(*(b.pts[k] - tail)) <= cfg.cross_gap_px:
                found.append((b, k, r))
    return found[0] if len(found) == 1 else None


def _resolve_broken_crossing(b: _Branch, k: int, r: bool, incoming: np.ndarray, tail: np.ndarray,
                             incident: dict, cfg: TraceConfig) -> bool:
    """Landing inside branch ``b`` at pixel ``k`` is a crossing whose two strands each broke on
    one side and joined on the other (a bend): one more loose end lies near the landing. Take the
    arm (forward ``False`` / backward ``True``) of the better pairing — our end with one arm, the
    other loose end with the other — by the summed cosines of the continuations."""
    arm = {False: _direction(b.pts[k:], cfg.dir_px), True: _direction(b.pts[k::-1], cfg.dir_px)}
    if float(incoming @ arm[not r]) < np.cos(cfg.max_gap_turn):
        return r
    for arms in incident.values():
        if len(arms) != 1 or arms[0][0].used:
            continue
        x, rev = arms[0]
        end_pts = x.pts[::-1] if rev else x.pts          # from the loose end into its branch
        q = end_pts[0].astype(float)
        if np.hypot(*(q - tail)) < 1.0 or np.hypot(*(q - b.pts[k])) > cfg.max_gap_px:
            continue
        arriving = -_direction(end_pts, cfg.dir_px)     # the other strand's direction at its end
        keep = float(incoming @ arm[r]) + float(arriving @ arm[not r])
        swap = float(incoming @ arm[not r]) + float(arriving @ arm[r])
        if swap > keep:
            return not r
    return r


def _split(b: _Branch, k: int, new: int, incident: dict, out_dir: dict, partner: dict,
           cfg: TraceConfig) -> tuple[_Branch, _Branch]:
    """Cut branch ``b`` at pixel ``k`` into ``head`` (b.a → new) and ``rest`` (new → b.b), and
    re-key the walk's tables (arms, their directions, crossing partners) from ``b`` to the parts."""
    head = _Branch(a=b.a, b=new, pts=b.pts[:k + 1])
    rest = _Branch(a=new, b=b.b, pts=b.pts[k:])
    swap = {(id(b), False): (head, False), (id(b), True): (rest, True)}
    for node in (b.a, b.b):
        incident[node] = [swap.get((id(x), r), (x, r)) for x, r in incident[node]]
    incident[new] = [(head, True), (rest, False)]
    out_dir[id(head), False] = out_dir[id(b), False]
    out_dir[id(rest), True] = out_dir[id(b), True]
    out_dir[id(head), True] = _direction(head.pts[::-1], cfg.dir_px)
    out_dir[id(rest), False] = _direction(rest.pts, cfg.dir_px)
    for key in list(partner):
        x, r = partner[key]
        if (id(x), r) in swap:
            partner[key] = swap[id(x), r]
    for key, (x, r) in swap.items():
        if key in partner:
            partner[id(x), r] = partner.pop(key)
    return head, rest


def _smooth(poly: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along the sequence with point-reflected ends (keeps the end points)."""
    if sigma <= 0 or len(poly) < 3:
        return poly
    m = min(int(4 * sigma) + 1, len(poly) - 1)
    head = 2 * poly[0] - poly[m:0:-1]
    tail = 2 * poly[-1] - poly[-2:-m - 2:-1]
    ext = np.concatenate([head, poly, tail])
    out = ndimage.gaussian_filter1d(ext, sigma, axis=0, mode="nearest")
    return out[m:m + len(poly)]


def _refine_centre(mask: np.ndarray, dist: np.ndarray, pts: np.ndarray, junctions: list[int],
                   cfg: TraceConfig) -> np.ndarray:
    """Sub-pixel centreline: shift every point along its normal to the centroid of the mask.

    A skeleton pixel is only within ±0.5 px of the centre and wanders with the aliasing of the
    mask's edges, which is a disparity error of the same size. The mask, bilinearly sampled on a
    window ±``refine_along_px`` along the thread and ±(half width + 2 px) across it, has its
    centroid across the thread much closer to the true centre line. Points within a width of a
    junction are left as they are (the other strand would pull the centroid).
    """
    n = len(pts)
    if n < 5:
        return pts
    t = np.gradient(pts, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    nrm = np.stack([-t[:, 1], t[:, 0]], axis=1)
    H, W = mask.shape
    ij = np.clip(np.round(pts[:, ::-1]).astype(int), 0, [H - 1, W - 1])
    r = float(np.median(dist[ij[:, 0], ij[:, 1]]))
    R = r + 2.0
    across = np.arange(-R, R + 0.25, 0.5)
    along = np.arange(-cfg.refine_along_px, cfg.refine_along_px + 1, 1.0)
    grid = pts[:, None, None, :] + along[None, :, None, None] * t[:, None, None, :] \
        + across[None, None, :, None] * nrm[:, None, None, :]
    m = cv2.remap(mask.astype(np.float32), grid[..., 0].reshape(n, -1).astype(np.float32),
                  grid[..., 1].reshape(n, -1).astype(np.float32), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).reshape(grid.shape[:3])
    wsum = m.sum(axis=(1, 2))
    off = np.where(wsum > 0, (m * across[None, None, :]).sum(axis=(1, 2)) / np.maximum(wsum, 1e-9), 0.0)
    off = np.clip(off, -1.0, 1.0)
    keep = np.zeros(n, dtype=bool)
    for j in junctions:
        keep[max(0, j - int(3 * R)):j + int(3 * R) + 1] = True
    off[keep] = 0.0
    off = _smooth(off[:, None], cfg.smooth_px)[:, 0]
    return pts + off[:, None] * nrm


@dataclass(frozen=True, kw_only=True)
class PreparedMask:
    """A mask's skeleton graph, computed once for every walk on it (:func:`prepare_mask`): the box
    around the mask (+ 4 px) cleaned of pinholes, its half widths, the pruned skeleton and its
    branches; ``offset`` (u, v) of the box in the image, ``shape`` the image's."""

    shape: tuple[int, int]
    offset: np.ndarray
    mask: np.ndarray
    dist: np.ndarray
    skeleton: np.ndarray
    rc: np.ndarray
    branches: list
    node_of: np.ndarray
    deg: np.ndarray
    joins: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   #: dash joins' midpoints (row, col, box)


def prepare_mask(mask: np.ndarray, cfg: TraceConfig | None = None) -> PreparedMask:
    """Steps 1–2 of the module doc on a non-empty H×W mask: crop, clean, skeletonise, prune."""
    cfg = cfg or TraceConfig()
    mask = np.asarray(mask).astype(bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be H×W, got shape {mask.shape}")
    if not mask.any():
        raise ValueError("the thread mask is empty")
    H, W = mask.shape
    # work in the box around the mask (+ a margin), shift back at the end
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    r0, c0 = max(rows[0] - 4, 0), max(cols[0] - 4, 0)
    crop = _clean(mask[r0:min(rows[-1] + 5, H), c0:min(cols[-1] + 5, W)], cfg)
    crop, sk, joins = _link_dashes(*_open_cycles(crop, skeletonize(crop)), cfg)
    dist = _half_width(crop)
    sk, (rc, branches, node_of, deg) = _prune(dist, sk, cfg)
    return PreparedMask(shape=(H, W), offset=np.array([c0, r0], dtype=float), mask=crop, dist=dist, skeleton=sk,
                        rc=rc, branches=branches, node_of=node_of, deg=deg, joins=joins)


def trace_thread(mask: np.ndarray, start_uv, cfg: TraceConfig | None = None, *,
                 prepared: PreparedMask | None = None) -> ThreadTrace:
    """The thread's ordered pixel sequence from the skeleton end point nearest ``start_uv`` (u, v).
    ``prepared``: :func:`prepare_mask` of this mask with this ``cfg``, when several walks share it."""
    cfg = cfg or TraceConfig()
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be H×W, got shape {mask.shape}")
    mask = mask.astype(bool)
    if not mask.any():
        raise ValueError("the thread mask is empty")
    start = np.asarray(start_uv, dtype=float).reshape(-1)
    if start.shape != (2,) or not np.all(np.isfinite(start)):
        raise ValueError(f"the start point must be (u, v) pixels, got {start_uv!r}")
    H, W = mask.shape
    if not (0 <= start[0] < W and 0 <= start[1] < H):
        raise ValueError(f"the start point {tuple(start)} lies outside the {W}×{H} image")

    prep = prepared if prepared is not None else prepare_mask(mask, cfg)
    if prep.shape != mask.shape:
        raise ValueError(f"the prepared mask is {prep.shape}, the mask {mask.shape}")
    c0, r0 = int(prep.offset[0]), int(prep.offset[1])
    offset = prep.offset
    start = start - offset
    mask, dist, rc, branches, node_of, deg = prep.mask, prep.dist, prep.rc, prep.branches, prep.node_of, prep.deg
    H, W = mask.shape
    end_px = np.flatnonzero(deg <= 1)
    if len(end_px) == 0:
        raise ValueError("the thread skeleton has no free end (a closed loop?)")
    d = np.hypot(rc[end_px, 1] - start[0], rc[end_px, 0] - start[1])
    near = [int(i) for i in np.argsort(d, kind="stable") if d[i] <= cfg.max_click_px]
    if not near:
        raise ValueError(f"no thread end within {cfg.max_click_px:.0f} px of ({start[0] + c0:.0f}, {start[1] + r0:.0f}); "
                         f"the nearest is {d.min():.0f} px away")
    # walk from the end nearest the click; when that walk is a fragment (a thread found in pieces
    # near its tip, the click nearer the fragment's inner end), from whichever end within reach
    # walks farthest
    best = None
    for k in near:
        for b in branches:
            b.used = False
        walk = _walk(branches, int(node_of[end_px[k]]), cfg)
        covered = sum(len(p) for p in walk[0])
        if best is None or covered > best[0]:
            best = (covered, k, walk)
        if covered >= cfg.min_walk_px:
            break
    _, k, (pieces, junction_pieces, gaps) = best
    tip_rc = rc[end_px[k]]

    pts, junction_at = [], []
    for i, p in enumerate(pieces):
        if i in junction_pieces:
            junction_at.append(sum(len(q) for q in pts))
        pts.append(p[:, ::-1].astype(float))    # (row, col) → (u, v)
    poly = np.concatenate(pts)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    out = _smooth(resample(poly, cfg.step_px)[0], cfg.smooth_px)
    if cfg.refine:
        j_raw = [min(int(round(arc[a] / cfg.step_px)), len(out) - 1) for a in junction_at]
        out = _refine_centre(mask, dist, out, j_raw, cfg)
    # the skeleton stops short of each end (by about a width): march on along the end direction
    # to the last mask pixel, then step back by what that pixel's footprint reaches beyond the
    # centre line's end (the mask's half width there minus half a pixel)
    head = 0.0
    for end in (0, -1):
        p = out[end]
        q = out[min(6, len(out) - 1)] if end == 0 else out[max(len(out) - 7, 0)]
        v = p - q
        nv = np.linalg.norm(v)
        if nv == 0:
            continue
        v /= nv
        r = float(dist[int(round(np.clip(p[1], 0, H - 1))), int(round(np.clip(p[0], 0, W - 1)))])
        t, reach = 0.0, 0.0
        while t < 4.0 * max(r, 1.0) + 2.0:
            t += 0.25
            x = p + t * v
            iu, iv = int(round(x[0])), int(round(x[1]))
            if not (0 <= iu < W and 0 <= iv < H) or not mask[iv, iu]:
                break
            reach = t
        ext_len = reach + 0.5 - r
        if ext_len > 0.25:
            ext = p + v * ext_len
            out = np.vstack([ext, out]) if end == 0 else np.vstack([out, ext])
            head = ext_len if end == 0 else head
    out = resample(out, cfg.step_px)[0]
    j = [min(int(round((arc[a] + head) / cfg.step_px)), len(out) - 1) for a in junction_at]
    if len(prep.joins):   # dashes joined in the mask that this walk went through count as gaps too
        from scipy.spatial import cKDTree

        gaps += int(np.sum(cKDTree(out).query(prep.joins[:, ::-1])[0] <= 2.0))
    return ThreadTrace(pixels=out + offset, tip=tip_rc[::-1].astype(float) + offset,
                       junction_indices=np.array(j, dtype=int), n_gaps=gaps)


# ----------------------------------------------------------------------------- coverage

@dataclass(frozen=True, kw_only=True)
class TraceCoverage:
    """How much of a mask's thread a traced sequence follows (:func:`trace_coverage`).

    fraction: of the mask's centre-line (skeleton) pixels, the share within ``near_px`` plus the
        local half width of the sequence.
    skeleton_px: the centre-line pixels counted.
    missed: the uncovered centre-line pieces of at least ``min_missed_px`` pixels that branch off
        the sequence (a loop the walk skipped at a crossing) or lie within ``reach_px`` of its far
        end (a stretch beyond a break it did not bridge), each as its (u, v) pixels (image
        coordinates), largest first.
    """

    fraction: float
    skeleton_px: int
    missed: tuple[np.ndarray, ...]

    @property
    def missed_px(self) -> int:
        return int(sum(len(m) for m in self.missed))

    @property
    def complete(self) -> bool:
        return not self.missed

    def reason(self, image: str) -> str:
        """Why a sequence with this coverage is not the whole thread (for a refusal)."""
        c = self.missed[0].mean(axis=0)
        more = f" and {len(self.missed) - 1} more piece(s)" if len(self.missed) > 1 else ""
        return (f"{image} image: the traced thread leaves {self.missed_px} px of the segmented thread untraced "
                f"(a piece of {len(self.missed[0])} px about ({c[0]:.0f}, {c[1]:.0f}){more}; "
                f"{100 * self.fraction:.0f} % of its centre line covered): the walk skipped a loop or a stretch "
                f"of it, so its length would be short")


def trace_coverage(mask: np.ndarray, trace: ThreadTrace, cfg: TraceConfig | None = None, *,
                   near_px: float = 3.0, min_missed_px: int = 50, reach_px: float | None = None,
                   prepared: PreparedMask | None = None) -> TraceCoverage:
    """Whether ``trace`` covers the thread of ``mask`` (the coverage check of a traced sequence):
    the mask's pruned centre line (:func:`prepare_mask`, dashes joined) against the sequence — a
    centre-line pixel is covered within ``near_px`` plus the mask's half width there. Uncovered
    pieces (8-connected) of ``min_missed_px`` pixels or more are the thread the walk left out when
    they branch off the sequence (they touch its covered centre line: a loop skipped at a crossing)
    or come within ``reach_px`` (default ``cfg.long_gap_px``, the longest break the walk bridges)
    of its far end (the thread beyond a break it did not bridge). Other pieces — a stray strand
    beside the thread, a fragment the network found elsewhere (5 of 6 uncovered pieces on the grey
    dashed renders of ``assent bench thread``) — are not reachable from it and are not counted.
    Both images skipping the same loop pair into a consistent but short 3D thread: only this check
    sees it."""
    from scipy.spatial import cKDTree

    cfg = cfg or TraceConfig()
    prep = prepared if prepared is not None else prepare_mask(mask, cfg)
    reach = cfg.long_gap_px if reach_px is None else float(reach_px)
    rc = np.argwhere(prep.skeleton)
    if len(rc) == 0:
        return TraceCoverage(fraction=1.0, skeleton_px=0, missed=())
    uv = rc[:, ::-1].astype(float) + prep.offset
    d, _ = cKDTree(np.asarray(trace.pixels, dtype=float)).query(uv)
    covered = d <= near_px + prep.dist[rc[:, 0], rc[:, 1]]
    left = np.zeros_like(prep.skeleton)
    left[rc[~covered, 0], rc[~covered, 1]] = True
    lab, n = ndimage.label(left, structure=np.ones((3, 3)))
    missed = []
    if n:
        sizes = np.bincount(lab[rc[:, 0], rc[:, 1]], minlength=n + 1)
        for k in np.flatnonzero(sizes >= min_missed_px):
            if k == 0:
                continue
            piece = lab[rc[:, 0], rc[:, 1]] == k
            touch = near_px + float(prep.dist[rc[piece, 0], rc[piece, 1]].max()) + 2.0
            beyond = float(np.linalg.norm(uv[piece] - trace.pixels[-1], axis=1).min())
            if d[piece].min() <= touch or beyond <= reach:
                missed.append(uv[piece])
    missed.sort(key=len, reverse=True)
    return TraceCoverage(fraction=float(covered.mean()), skeleton_px=int(len(rc)), missed=tuple(missed))


class TraceCoverageError(ValueError):
    """A traced sequence that leaves part of the segmented thread out (:func:`trace_coverage`) and
    could not be completed: the reason says which image, how much and where. ``left``/``right``:
    the pair as traced; ``coverage``: both images' :class:`TraceCoverage` (left, right)."""

    def __init__(self, reason: str, left: ThreadTrace | None = None, right: ThreadTrace | None = None,
                 coverage: tuple = ()) -> None:
        super().__init__(reason)
        self.left, self.right, self.coverage = left, right, tuple(coverage)

    def untraced_from(self) -> tuple[int, int]:
        """Per image, the first sequence index the untraced pieces attach to (nearest sequence
        pixel to any of them); the sequence's length when an image missed nothing."""
        out = []
        for t, c in ((self.left, self.coverage[0]), (self.right, self.coverage[1])):
            k = t.S
            for piece in c.missed:
                d = np.linalg.norm(t.pixels[:, None, :] - piece[None, ::4, :], axis=2).min(axis=1)
                k = min(k, int(np.argmin(d)))
            out.append(k)
        return out[0], out[1]


def _order_piece(piece_uv: np.ndarray) -> np.ndarray | None:
    """A missed centre-line piece's pixels in order along it, end to end; None when it is not one
    simple strand (a junction or a cycle inside it)."""
    uv = np.round(piece_uv).astype(int)
    lo = uv.min(axis=0)
    sk = np.zeros(tuple((uv.max(axis=0) - lo + 1)[::-1]), dtype=bool)
    sk[uv[:, 1] - lo[1], uv[:, 0] - lo[0]] = True
    rc, nbrs, _ = _pixel_graph(sk)
    deg = np.array([len(n) for n in nbrs])
    ends = np.flatnonzero(deg == 1)
    if len(ends) != 2 or (deg > 2).any():
        return None
    order, prev, cur = [int(ends[0])], -1, int(ends[0])
    while True:
        nxt = [x for x in nbrs[cur] if x != prev]
        if not nxt:
            break
        prev, cur = cur, nxt[0]
        order.append(cur)
    if len(order) != len(rc):
        return None
    return rc[order][:, ::-1].astype(float) + lo


def _splice_loop(trace: ThreadTrace, piece_uv: np.ndarray, cfg: TraceConfig) -> ThreadTrace | None:
    """The sequence with a skipped loop put back: a missed piece whose two ends both lie within
    ``max_gap_px`` of the sequence, near one place on it (within ``merge_px`` + ``max_gap_px`` of
    arc length — the crossing the walk turned off at), is inserted there, in the direction that
    continues the sequence best on the way in and on the way out (a crossing is passed straight
    through). None when the piece is not such a loop."""
    C = _order_piece(piece_uv)
    if C is None or len(C) < 2:
        return None
    P = np.asarray(trace.pixels, dtype=float)
    if len(P) < 3:
        return None
    d0, d1 = np.linalg.norm(P - C[0], axis=1), np.linalg.norm(P - C[-1], axis=1)
    i0, i1 = int(np.argmin(d0)), int(np.argmin(d1))
    step = max(cfg.step_px, 1e-9)
    if max(d0[i0], d1[i1]) > cfg.max_gap_px or abs(i0 - i1) * step > cfg.merge_px + cfg.max_gap_px:
        return None
    k = max(min(i0, i1), 1)
    k = min(k, len(P) - 2)
    back, ahead = P[k] - P[max(k - cfg.dir_px, 0)], P[min(k + cfg.dir_px, len(P) - 1)] - P[k]

    def unit(v):
        return v / max(float(np.linalg.norm(v)), 1e-9)

    best = None
    for Q in (C, C[::-1]):
        n = min(cfg.dir_px, len(Q) - 1)
        into, out_of = unit(Q[n] - P[k]), unit(P[min(k + cfg.dir_px, len(P) - 1)] - Q[-1 - n])
        cost = 2.0 - float(unit(back) @ into) - float(out_of @ unit(ahead))
        if best is None or cost < best[0]:
            best = (cost, Q)
    poly = np.concatenate([P[: k + 1], best[1], P[k + 1:]])
    out = resample(poly, cfg.step_px)[0]
    arc_at = float(np.linalg.norm(np.diff(P[: k + 1], axis=0), axis=1).sum()) if k > 0 else 0.0
    added = float(np.linalg.norm(np.diff(np.concatenate([P[k:k + 1], best[1], P[k + 1:k + 2]]), axis=0),
                                 axis=1).sum())
    j = [int(x) if x <= k else int(round(x + added / step)) for x in trace.junction_indices]
    j = sorted({min(x, len(out) - 1) for x in j} | {min(int(round(arc_at / step)), len(out) - 1)})
    return ThreadTrace(pixels=out, tip=trace.tip.copy(), junction_indices=np.array(j, dtype=int),
                       n_gaps=trace.n_gaps + 1)


def _complete(left_mask, right_mask, left: ThreadTrace, right: ThreadTrace, cfg: TraceConfig,
              lo: float, hi: float, prep: "_PairPrep | None" = None) -> tuple[ThreadTrace, ThreadTrace]:
    """The coverage check of a stereo pair of sequences (:func:`trace_coverage`, both images) and
    what completes it: one image's sequence whole and the other's short — the short one read along
    the whole one (:func:`guided_right_trace`); both short by a loop — the loop put back in each
    (:func:`_splice_loop`). Raises :class:`TraceCoverageError` when neither makes both whole and
    still agreeing in length."""
    prep = prep if prep is not None else _PairPrep(left_mask, right_mask)

    def coverage(pair):
        return [trace_coverage(m, t, cfg, prepared=prep(i, cfg)) for i, (m, t) in
                enumerate(((left_mask, pair[0]), (right_mask, pair[1])))]

    cov = coverage((left, right))
    if all(c.complete for c in cov):
        return left, right
    why_not = ""  # why the guided re-read could not complete the short image, said with the refusal
    if cov[0].complete or cov[1].complete:
        try:
            if cov[0].complete:
                pair = (left, guided_right_trace(right_mask, left, lo, hi))
            else:
                pair = (guided_right_trace(left_mask, right, lo, hi, reverse=True), right)
            again = coverage(pair)
            if all(c.complete for c in again):
                return pair
        except ValueError as err:
            why_not = f"; reading it along the other image failed: {err}"
    else:
        fixed = []
        for t, c in ((left, cov[0]), (right, cov[1])):
            for piece in c.missed:
                t2 = _splice_loop(t, piece, cfg)
                if t2 is None:
                    break
                t = t2
            fixed.append(t)
        if sequences_agree(fixed[0].S, fixed[1].S):
            again = coverage(fixed)
            if all(c.complete for c in again):
                return fixed[0], fixed[1]
    bad = next(i for i, c in enumerate(cov) if not c.complete)
    raise TraceCoverageError(cov[bad].reason(("left", "right")[bad]) + why_not, left, right, cov)


def find_right_tips(right_mask: np.ndarray, left_trace: ThreadTrace, *, max_row_px: float = 6.0,
                    min_disparity: float = 0.0, max_disparity: float = 200.0,
                    prepared: PreparedMask | None = None) -> list[np.ndarray]:
    """Candidate thread tips in the right image of a rectified pair, best first.

    The right skeleton's end points within ``max_row_px`` rows of the left tip and at a disparity
    u_l − u_r in [min_disparity, max_disparity] px, ranked by row distance plus 5·(1 − cos) of
    the angle between their first ten pixels and the way the left trace leaves its tip.
    """
    m = np.asarray(right_mask).astype(bool)
    if m.ndim != 2 or not m.any():
        raise ValueError("the right thread mask is empty" if m.ndim == 2 else f"mask must be H×W, got {m.shape}")
    prep = prepared if prepared is not None else prepare_mask(m)
    rc, nbrs, _ = _pixel_graph(prep.skeleton)
    rc = rc + prep.offset[::-1].astype(int)
    tip = left_trace.pixels[0]
    out_dir = left_trace.pixels[min(10, left_trace.S - 1)] - tip
    out_dir = out_dir / max(np.linalg.norm(out_dir), 1e-9)
    found = []
    for i in (i for i, n in enumerate(nbrs) if len(n) <= 1):
        u, v = rc[i, 1], rc[i, 0]
        disp = tip[0] - u
        dv = abs(v - tip[1])
        if dv > max_row_px or not (min_disparity <= disp <= max_disparity):
            continue
        # direction of the right thread leaving this end: walk ten pixels
        prev, cur, path = -1, i, [i]
        for _ in range(10):
            nxt = [x for x in nbrs[cur] if x != prev]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            path.append(cur)
        d = (rc[path[-1], ::-1] - rc[i, ::-1]).astype(float)
        d /= max(np.linalg.norm(d), 1e-9)
        found.append((dv + 5.0 * (1.0 - float(d @ out_dir)), np.array([u, v], dtype=float)))
    if not found:
        raise ValueError(f"no thread end in the right image within {max_row_px:.0f} rows of the left tip "
                         f"({tip[0]:.0f}, {tip[1]:.0f}) at a disparity in [{min_disparity:.0f}, {max_disparity:.0f}] px")
    return [uv for _, uv in sorted(found, key=lambda x: x[0])]


#: other readings of a broken (dashed) mask, tried when the two sequences disagree in length: no
#: joining of dashes; joining without cutting corners; cutting gentler corners
def _fallbacks(cfg: TraceConfig) -> tuple[TraceConfig, ...]:
    return (replace(cfg, link_px=0.0), replace(cfg, corner_turn=np.pi), replace(cfg, corner_turn=np.deg2rad(50.0)))


def _right_trace(right_mask, left: ThreadTrace, cfg: TraceConfig, lo: float, hi: float, n_candidates: int,
                 prep: PreparedMask | None = None) -> ThreadTrace:
    prep = prep if prep is not None else prepare_mask(right_mask, cfg)
    tips = find_right_tips(right_mask, left, min_disparity=lo - 2.0, max_disparity=hi + 2.0, prepared=prep)
    best, err = None, None
    for tip in tips[:n_candidates]:
        try:
            right = trace_thread(right_mask, tip, cfg, prepared=prep)
        except ValueError as e:
            err = e
            continue
        if best is None or abs(right.S - left.S) < abs(best.S - left.S):
            best = right
        if abs(best.S - left.S) <= max(20, 0.02 * left.S):
            break
    if best is None:
        raise err
    return best


def guided_right_trace(right_mask: np.ndarray, left: ThreadTrace, lo: float, hi: float, *, window_px: float = 3.0,
                       min_matched: float = 0.5, max_gap_px: float = 40.0, smooth: float = 3.0,
                       follow: float = 0.2, reverse: bool = False) -> ThreadTrace:
    """The right sequence read along the left one (a rectified pair): each left pixel (u, v) is
    matched to the right mask on row v at the disparity d = u − u_r nearest the one tracked so far
    (within ``window_px``; the tracked d follows each match by ``follow`` of the difference, so
    that a stray strand in the window for a few rows cannot carry it off — the disparity of a thread
    lying on tissue changes slowly along it), and the right sequence is the left one shifted by d(φ) — interpolated
    over the dashes' gaps, Gaussian-smoothed over ``smooth`` steps. The walk order is the left
    trace's, so a crossing or a gap that the right image's own walk reads another way (a thread in
    dashes) cannot change it. The tracking starts at the disparity in [lo, hi] px that most of the
    left tip's first 60 pixels find on their rows. ``reverse``: the other way round — the left
    sequence read along a right one (``right_mask`` is then the left image's mask, ``left`` the
    right sequence, and d = u_l − u is still the disparity).

    Where the thread runs along the rows a row says little about d: such pixels (|dv/ds| < 0.3)
    neither count nor steer. Refused (ValueError, with where) when fewer than ``min_matched`` of
    the others find the right mask, or when no match at all is found over ``max_gap_px`` of the
    left sequence (the right image lost the thread there)."""
    m = np.asarray(right_mask).astype(bool)
    if m.ndim != 2 or not m.any():
        raise ValueError("the right thread mask is empty" if m.ndim == 2 else f"mask must be H×W, got {m.shape}")
    H, W = m.shape
    P = left.pixels
    S = len(P)
    if S < 2:
        raise ValueError("the left sequence is too short to guide the right one")
    tangent = np.gradient(P, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    steer = np.abs(tangent[:, 1]) >= 0.3
    rows = np.clip(np.round(P[:, 1]).astype(int), 0, H - 1)
    cols_of = {}

    def candidates(k: int) -> np.ndarray:
        r = rows[k]
        if r not in cols_of:
            cols_of[r] = np.flatnonzero(m[r])
        return (cols_of[r] - P[k, 0]) if reverse else (P[k, 0] - cols_of[r])   # disparities on that row

    votes = np.concatenate([d[(d >= lo) & (d <= hi)] for d in (candidates(k) for k in range(min(60, S)))] or
                           [np.zeros(0)])
    if not len(votes):
        raise ValueError(f"no right-image thread on the rows of the left tip ({P[0, 0]:.0f}, {P[0, 1]:.0f}) at a "
                         f"disparity in [{lo:.0f}, {hi:.0f}] px")
    hist = np.bincount(np.round(votes - lo).astype(int))
    d_prev = lo + float(np.argmax(np.convolve(hist, np.ones(3), mode="same")))
    d = np.full(S, np.nan)
    found = np.zeros(S, bool)
    for k in range(S):
        c = candidates(k)
        near = c[np.abs(c - d_prev) <= window_px]
        if not len(near):
            continue
        found[k] = True
        if steer[k]:
            d[k] = float(np.mean(near))
            d_prev += follow * (d[k] - d_prev)     # low-pass: a stray strand in the window for a few rows cannot carry it off
    matched = found[steer].mean() if steer.any() else float(found.mean())
    if matched < min_matched:
        this, other = ("left", "right") if reverse else ("right", "left")
        raise ValueError(f"the {this} image's thread does not follow the {other} one: {100 * matched:.0f} % of the "
                         f"{other} pixels find it on their rows (at least {100 * min_matched:.0f} % needed)")
    step = float(np.median(np.linalg.norm(np.diff(P, axis=0), axis=1))) or 1.0
    idx = np.flatnonzero(found)
    gaps = np.diff(np.concatenate([[-1], idx, [S]])) - 1
    worst = int(np.argmax(gaps))
    if gaps[worst] * step > max_gap_px:
        at = P[min(idx[worst - 1] + 1 if worst > 0 else 0, S - 1)]
        this, other = ("left", "right") if reverse else ("right", "left")
        raise ValueError(f"the {this} image loses the thread for {gaps[worst] * step:.0f} px from the {other} pixel "
                         f"({at[0]:.0f}, {at[1]:.0f}) on (at most {max_gap_px:.0f} px bridged)")
    ok = np.isfinite(d)
    if ok.sum() < 2:
        raise ValueError("too few right-image matches across the rows to read the disparity along the thread")
    dd = np.interp(np.arange(S), np.flatnonzero(ok), d[ok])
    if smooth > 0:
        dd = ndimage.gaussian_filter1d(dd, smooth, mode="nearest")
    pixels = P + np.stack([dd if reverse else -dd, np.zeros(S)], axis=1)
    return ThreadTrace(pixels=pixels, tip=pixels[0].copy(), junction_indices=left.junction_indices.copy(),
                       n_gaps=int(np.sum(gaps > 0)))


def sequences_agree(S_l: int, S_r: int, max_mismatch: int = 20, max_mismatch_frac: float = 0.04) -> bool:
    """Alg. 1 line 2: |S_l − S_r| within max(max_mismatch, max_mismatch_frac·min(S_l, S_r)) px (the
    bound of :class:`~core.perception.thread3d.SSPConfig`)."""
    return abs(S_l - S_r) <= max(max_mismatch, int(max_mismatch_frac * min(S_l, S_r)))


def trace_stereo(left_mask: np.ndarray, right_mask: np.ndarray, click_uv, *, camera=None,
                 depth_range: tuple[float, float] = (0.02, 0.5),
                 cfg: TraceConfig | None = None, n_candidates: int = 3,
                 left: ThreadTrace | None = None, coverage: bool = True,
                 prepared: tuple[PreparedMask | None, PreparedMask | None] = (None, None)
                 ) -> tuple[ThreadTrace, ThreadTrace]:
    """Both sequences of eq. (4), tip first, from a click near the tip in the left image.

    ``camera`` (a :class:`~core.geometry.camera.StereoCameraModel`) bounds the right tip's
    disparity by ``depth_range`` (m); without it any disparity in [0, 200] px is accepted. Of the
    ``n_candidates`` best-ranked right tips (:func:`find_right_tips`), the one whose trace is
    closest in length to the left one is kept (a stray blob's end on the same row loses).
    ``left``: the left sequence when already traced from this click (it is not traced again).

    When the two disagree in length (:func:`sequences_agree`) — on a mask broken into dashes, a
    crossing whose strands the segmentation broke is read one way in one image and another way in
    the other — each image is read again the other ways (:func:`_fallbacks`) and, of the pairs
    that agree, the longest is kept (a wrong turn at a crossing skips a loop: the shorter reading is
    the suspect one) unless it is shorter than 85 % of the first left reading (then both images
    were cut short: the first pair is returned, and Alg. 1 refuses it). When none agrees and the
    right image's own walk is the shorter (it lost the thread at a dash or a crossing), or when
    no right walk starts at all, the right sequence is read along the longest left reading
    (:func:`guided_right_trace`); failing that, the closest pair (which Alg. 1 then refuses).

    ``coverage``: a pair that agrees in length is also checked against the masks
    (:func:`trace_coverage`): when both images' walks skip the same loop they agree and are still
    short. A short pair is completed (:func:`_complete`) or refused with
    :class:`TraceCoverageError` — never returned short.

    ``prepared``: :func:`prepare_mask` of the left and/or right mask with ``cfg``, when already made
    (each mask is prepared once per configuration: every walk and coverage check shares it).
    """
    cfg = cfg or TraceConfig()
    prep = _PairPrep(left_mask, right_mask, cfg, prepared)
    pair = _trace_stereo(left_mask, right_mask, click_uv, camera=camera, depth_range=depth_range, cfg=cfg,
                         n_candidates=n_candidates, left=left, prep=prep)
    if not coverage:
        return pair
    lo, hi = 0.0, 200.0
    if camera is not None:
        lo, hi = (float(camera.disparity_from_depth(z)) for z in (depth_range[1], depth_range[0]))
    if sequences_agree(pair[0].S, pair[1].S):
        return _complete(left_mask, right_mask, pair[0], pair[1], cfg, lo, hi, prep)
    try:                                 # disagreeing: completing the short one(s) may make them agree
        return _complete(left_mask, right_mask, pair[0], pair[1], cfg, lo, hi, prep)
    except TraceCoverageError:
        return pair                      # Alg. 1 refuses it with its own reason


class _PairPrep:
    """:func:`prepare_mask` of a stereo pair's two masks (0: left, 1: right), made once per
    :class:`TraceConfig` and shared by every walk and coverage check of one :func:`trace_stereo`."""

    def __init__(self, left_mask, right_mask, cfg: TraceConfig | None = None,
                 given: tuple[PreparedMask | None, PreparedMask | None] = (None, None)) -> None:
        self.masks = (left_mask, right_mask)
        self._made: dict = {(i, cfg): p for i, p in enumerate(given) if p is not None and cfg is not None}

    def __call__(self, i: int, cfg: TraceConfig) -> PreparedMask:
        key = (i, cfg)
        if key not in self._made:
            self._made[key] = prepare_mask(self.masks[i], cfg)
        return self._made[key]


def _trace_stereo(left_mask, right_mask, click_uv, *, camera, depth_range, cfg: TraceConfig, n_candidates: int,
                  left: ThreadTrace | None, prep: _PairPrep | None = None) -> tuple[ThreadTrace, ThreadTrace]:
    """:func:`trace_stereo` without the coverage check."""
    prep = prep if prep is not None else _PairPrep(left_mask, right_mask)
    if left is None:
        left = trace_thread(left_mask, click_uv, cfg, prepared=prep(0, cfg))
    lo, hi = 0.0, 200.0
    if camera is not None:
        lo, hi = (float(camera.disparity_from_depth(z)) for z in (depth_range[1], depth_range[0]))
    try:
        right = _right_trace(right_mask, left, cfg, lo, hi, n_candidates, prep(1, cfg))
        if sequences_agree(left.S, right.S):
            return left, right
        first_err = None
    except ValueError as e:
        right, first_err = None, e
    lefts, rights = [left], [right] if right is not None else []
    for alt in _fallbacks(cfg):
        try:
            lefts.append(trace_thread(left_mask, click_uv, alt, prepared=prep(0, alt)))
        except ValueError:
            pass
    for alt in (cfg, *_fallbacks(cfg)):
        for lt in lefts:
            try:
                rights.append(_right_trace(right_mask, lt, alt, lo, hi, n_candidates, prep(1, alt)))
            except ValueError:
                pass
    if not rights:
        guided = _guided(left_mask, right_mask, lefts, [], lo, hi)
        if guided is None:
            raise first_err
        return guided
    pairs = [(not sequences_agree(lt.S, rt.S), -min(lt.S, rt.S) if sequences_agree(lt.S, rt.S) else abs(lt.S - rt.S),
              i, j) for i, lt in enumerate(lefts) for j, rt in enumerate(rights)]
    _, _, i, j = min(pairs)
    if sequences_agree(lefts[i].S, rights[j].S) and min(lefts[i].S, rights[j].S) >= 0.85 * left.S:
        return lefts[i], rights[j]
    # no two readings agree, or only readings that cut the thread short of the first left one: one
    # image's own walk lost the thread (at a dash or a crossing; a wrong turn skips a loop, so the
    # shorter walk is the suspect), so that image is read along the other's longest reading
    guided = _guided(left_mask, right_mask, lefts, rights, lo, hi)
    if guided is not None:
        return guided
    if sequences_agree(lefts[i].S, rights[j].S) and right is not None:
        return left, right               # no reading to trust: the first pair, which Alg. 1 refuses
    return lefts[i], rights[j]


def _guided(left_mask, right_mask, lefts: list[ThreadTrace], rights: list[ThreadTrace], lo: float, hi: float
            ) -> tuple[ThreadTrace, ThreadTrace] | None:
    """The longest reading of either image with the other image read along it (:func:`guided_right_trace`)."""
    lt = max(lefts, key=lambda t: t.S)
    rt = max(rights, key=lambda t: t.S) if rights else None
    try:
        if rt is not None and rt.S > lt.S + 20:
            return guided_right_trace(left_mask, rt, lo, hi, reverse=True), rt
        return lt, guided_right_trace(right_mask, lt, lo, hi)
    except ValueError:
        return None
