"""``assent bench thread``: thread segmentation, 3D length error and detect→plan latency (paper 002).

On freshly rendered held-out samples (``core.sim.thread_images``, seeds from
``HELD_OUT_SEED_START + 200``: never used to train the U-Net, nor to tune Assent's 3D
parameters, which were set on seeds +100…+106), ``--per-class`` threads (7 by default, as
Table III) of each of curved / one-crossing / two-crossing × 110 / 190 mm:

* ``iou``, ``dice``, ``recall``: the shipped thread U-Net on both images (mean per image), when
  ``models/thread_unet.pt`` exists (else reported as ``null`` and named in ``missing``);
* ``length_error_mm_mean``: |length − truth| of the SSP reconstruction (Alg. 1) from the
  ground-truth masks, traced from a click 7 px from the true tip; ``length_error_mm_max_class``
  its worst class mean; ``naive_length_error_mm_mean``: the same-index pairing (Table III w/o);
* ``detect_plan_ms_median``: the fast path — both images segmented by the lean network
  (``models/thread_unet_fast.pt``, bfloat16 where the CPU has it natively), traced,
  reconstructed and the grasp pose + trial plan computed
  (:func:`core.perception.thread_pipeline.detect_thread`; median over the timed samples, which
  are spread over the six classes); ``detect_plan_ms_median_float32``: the same with the
  shipped U-Net in float32 (the plain path), timed in the same loop, sample by sample, so that
  ``fast_over_float32`` (the median of the per-sample ratios) compares the two under the same
  load; ``detect_plan_ms_median_float32_1thread``: the plain path with one torch thread (on two
  cores that other processes load, one thread often beats two; the two images one after the
  other); ``detect_plan_ms_median_float32_sequential``: the plain path with the two images one
  after the other on two torch threads (before ``ThreadSegmenter.pair`` ran them at once, one
  torch thread each) and ``pair_parallel_over_sequential`` the median per-sample ratio of the two,
  timed in the same loop; ``cpu_load_1min`` is the load average seen. Without a model its figure is ``null``;
  ``trace_plan_ms_median`` (everything but segmentation) is given either way.
* ``fast_iou`` / ``fast_dice`` / ``fast_recall`` and ``fast_seg_mask_length_error_mm_mean``: the
  fast path's network on the same images, beside the shipped one's.
* ``dashed_refusals`` (of ``dashed_threads``, ``--dashed``, 40 by default; issue 11 part 5's
  ≤ 1 in 40): threads at the image's resolution limit, seeds from ``HELD_OUT_SEED_START + 400``
  (used nowhere else; ``--dashed-seed`` for another held-out range), over all six classes. Two
  readings: ``dashed_gt_*`` cuts the ground-truth masks into dashes
  (:func:`core.sim.thread_images.dashed_mask`: gaps of 2–8 px every 10–30 px, independently in
  each image) and traces them; ``dashed_unet_*`` renders the same scenes grey on grey with a
  0.10–0.15 mm thread (1–2 px wide, ``grey=True``) and runs the whole perception on the U-Net's
  masks. ``dashed_refusals`` is the larger of the two; every refusal's reason is in the details,
  with the length error of the others.
* ``segment_gflop_per_image``: what one 640×480 pass of the float32 network costs (GFLOP,
  torch's FlopCounterMode): with the CPU's FMA throughput, the floor of the segmentation time
  (docs/thread_grasp.md).

The report's ``env`` block names the CPU (model, the flags that decide the fast path: AVX2, FMA,
AVX-512, AVX-512 BF16, AMX, VNNI), torch's CPU capability and threads, and whether bfloat16 runs
natively.

Details: per-class means, every thread's errors, length errors from the U-Net's masks, the
reconstruction without SSP sampling (aligned pairs only), and the grasp axes' angles to the true
tangent/normal on the reconstructed threads (degrees). mm and degrees are report units only.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from core.bench.common import add_json_argument, median, progress, report

CLASSES = [(s, L) for s in ("curved", "one_crossing", "two_crossings") for L in (0.11, 0.19)]
SEED_OFFSET = 200


def add_arguments(parser) -> None:
    add_json_argument(parser)
    parser.add_argument("--per-class", type=int, default=7, help="threads per shape × length class (default 7)")
    parser.add_argument("--timed", type=int, default=12, help="samples timed for the latency figure")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats per sample")
    parser.add_argument("--model", default=None, help="thread U-Net weights (default models/thread_unet.pt)")
    parser.add_argument("--fast-model", default=None,
                        help="the fast path's network (default: models/thread_unet_fast.pt when it ships, else the "
                             "shipped U-Net in the CPU's fastest precision)")
    parser.add_argument("--dashed", type=int, default=40,
                        help="threads at the resolution limit, segmented in dashes, for the refusal rate (default 40)")
    parser.add_argument("--dashed-seed", type=int, default=None,
                        help="first seed of those threads (default HELD_OUT_SEED_START + 400; must be held out)")


def _scores(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    inter = np.count_nonzero(pred & gt)
    union = np.count_nonzero(pred | gt)
    return {"iou": inter / union if union else 1.0,
            "dice": 2 * inter / (np.count_nonzero(pred) + np.count_nonzero(gt)) if union else 1.0,
            "recall": inter / np.count_nonzero(gt)}


def cpu_environment() -> dict:
    """The CPU facts the fast path depends on (Linux /proc/cpuinfo where readable)."""
    import platform

    import torch

    from core.perception.thread_seg import native_bfloat16

    model, flags = platform.processor(), set()
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name") and model in ("", platform.processor()):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    wanted = ("avx2", "fma", "f16c", "avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni", "amx_bf16", "amx_int8",
              "amx_tile")
    return {"cpu_model": model, "cpu_flags": {f: f in flags for f in wanted},
            "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch_threads": torch.get_num_threads(), "native_bfloat16": native_bfloat16()}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def run(args) -> int:
    import json
    import os
    from pathlib import Path

    import torch

    from core.bench.common import environment
    from core.geometry.camera import StereoFrame
    from core.perception.thread3d import SSPConfig, reconstruct, reconstruct_naive
    from core.perception.thread_pipeline import ThreadDetection, detect_thread
    from core.perception.thread_trace import trace_stereo
    from core.planning.thread_grasp import grasp_pose
    from core.sim.thread_images import HELD_OUT_SEED_START, render_thread_sample
    from core.tools.thread3d import detect_and_plan

    if args.dashed_seed is not None and args.dashed_seed < HELD_OUT_SEED_START:
        raise ValueError(f"--dashed-seed must be ≥ {HELD_OUT_SEED_START}: lower seeds are training data")
    torch.set_num_threads(2)
    segmenter, fast, plain, missing = None, None, None, []
    from core.perception.thread_seg import DEFAULT_MODEL, FAST_MODEL, load_fast_segmenter, load_thread_segmenter
    try:
        segmenter = load_thread_segmenter(args.model or DEFAULT_MODEL)
        plain = load_thread_segmenter(args.model or DEFAULT_MODEL, precision="float32")
    except FileNotFoundError as e:
        missing.append(f"thread U-Net: {e}")
    try:
        fast = load_thread_segmenter(args.fast_model) if args.fast_model else load_fast_segmenter()
    except FileNotFoundError as e:
        missing.append(f"fast-path network: {e}")
    fast_path = str(args.fast_model or (FAST_MODEL if FAST_MODEL.exists() else DEFAULT_MODEL))
    same_net = fast is not None and plain is not None and fast_path == str(args.model or DEFAULT_MODEL) \
        and fast.dtype == plain.dtype
    load = [os.getloadavg()[0]]

    aligned_only = replace(SSPConfig(), n_samples=1, sigma=0.0, TS=0.006)
    rows, seg_scores, fast_scores, samples = [], [], [], []
    jobs = [(shape, L, HELD_OUT_SEED_START + SEED_OFFSET + i) for shape, L in CLASSES for i in range(args.per_class)]
    for shape, L, seed in progress(jobs, desc="thread bench"):
        s = render_thread_sample(seed, shape=shape, length=L)
        cam = s.camera
        click = s.tip_left + np.array([5.0, -5.0])                 # 7 px from the true tip
        row = {"shape": shape, "length_mm": L * 1e3, "seed": seed}
        try:
            left, right = trace_stereo(s.mask_left, s.mask_right, click, camera=cam)
            T = reconstruct(cam, left.pixels, right.pixels, rng=seed)
            row["error_mm"] = (T.length - s.length) * 1e3
            row["naive_error_mm"] = (reconstruct_naive(cam, left.pixels, right.pixels).length - s.length) * 1e3
            row["aligned_only_error_mm"] = (reconstruct(cam, left.pixels, right.pixels, aligned_only).length
                                            - s.length) * 1e3
            g = grasp_pose(T.points, rng=seed)
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(s.curve, axis=0), axis=1))])
            i = int(np.searchsorted(arc, 0.025))
            t_true = s.curve[i + 1] - s.curve[i - 1]
            t_true /= np.linalg.norm(t_true)
            row["grasp_point_error_mm"] = float(np.linalg.norm(g.X_g - s.curve[i])) * 1e3
            row["jaw_x_error_deg"] = _angle_deg(g.T_c_j[:3, 0], t_true)
            row["jaw_z_error_deg"] = _angle_deg(g.T_c_j[:3, 2], -s.normals[i])   # generator normals face the camera
        except ValueError as e:
            row["failure"] = str(e)
        if segmenter is not None:
            pl, pr = segmenter(s.left), segmenter(s.right)
            sc = [_scores(pl, s.mask_left), _scores(pr, s.mask_right)]
            seg_scores += sc
            row["seg_iou"] = float(np.mean([x["iou"] for x in sc]))
            try:
                d = detect_and_plan(None, None, cam, click, masks=(pl, pr), seed=seed)
                row["seg_error_mm"] = (d.thread.length - s.length) * 1e3
            except ValueError as e:
                row["seg_failure"] = str(e)
        if fast is not None and same_net:
            row["fast_seg_iou"] = row.get("seg_iou")
            if "seg_error_mm" in row:
                row["fast_seg_error_mm"] = row["seg_error_mm"]
            fast_scores += sc
        elif fast is not None:
            fl, fr = fast(s.left), fast(s.right)
            sc = [_scores(fl, s.mask_left), _scores(fr, s.mask_right)]
            fast_scores += sc
            row["fast_seg_iou"] = float(np.mean([x["iou"] for x in sc]))
            try:
                d = detect_and_plan(None, None, cam, click, masks=(fl, fr), seed=seed)
                row["fast_seg_error_mm"] = (d.thread.length - s.length) * 1e3
            except ValueError as e:
                row["fast_seg_failure"] = str(e)
        rows.append(row)
        if "failure" not in row:
            samples.append(s)
    load.append(os.getloadavg()[0])
    # the timed samples: spread evenly over the list (all six classes), not its first rows
    step = max(len(samples) / max(args.timed, 1), 1.0)
    timed = [samples[int(i * step)] for i in range(min(args.timed, len(samples)))]

    # latency: the whole detect → plan on a stereo pair, the fast path and the plain float32 one
    # interleaved sample by sample (the same load for both)
    lat = {"fast": [], "float32": [], "float32_1thread": [], "float32_sequential": []}
    ratios, par_ratios, lat_noseg = [], [], []
    stages = {k: {} for k in lat}
    seq = replace(plain, parallel_pair=False) if plain is not None else None   # one image after the other
    paths = [(k, seg) for k, seg in (("fast", fast), ("float32", plain), ("float32_1thread", seq),
                                     ("float32_sequential", seq)) if seg is not None]
    for s in progress(timed, desc="timing"):
        click = s.tip_left + np.array([5.0, -5.0])
        frame = StereoFrame(left=s.left, right=s.right, camera=s.camera)
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            detect_and_plan(None, None, s.camera, click, masks=(s.mask_left, s.mask_right), seed=0)
            lat_noseg.append((time.perf_counter() - t0) * 1e3)
            here = {}
            for name, seg in paths:
                torch.set_num_threads(1 if name.endswith("1thread") else 2)
                t0 = time.perf_counter()
                d = detect_thread(frame, click, seg)
                here[name] = (time.perf_counter() - t0) * 1e3
                torch.set_num_threads(2)
                lat[name].append(here[name])
                if isinstance(d, ThreadDetection):
                    for k, v in d.timings_ms.items():
                        stages[name].setdefault(k, []).append(v)
            if "fast" in here and "float32" in here:
                ratios.append(here["fast"] / here["float32"])
            if "float32_sequential" in here:
                par_ratios.append(here["float32"] / here["float32_sequential"])
        load.append(os.getloadavg()[0])

    dashed = _dashed_threads(args.dashed, segmenter, args.dashed_seed)

    def mean_abs(key, sel=lambda r: True):
        v = [abs(r[key]) for r in rows if key in r and sel(r)]
        return float(np.mean(v)) if v else None

    per_class = {f"{sh}_{int(L * 1e3)}mm": {
        "n": sum(1 for r in rows if r["shape"] == sh and r["length_mm"] == L * 1e3 and "error_mm" in r),
        "failures": sum(1 for r in rows if r["shape"] == sh and r["length_mm"] == L * 1e3 and "failure" in r),
        "length_error_mm_mean": mean_abs("error_mm", lambda r, sh=sh, L=L: r["shape"] == sh and r["length_mm"] == L * 1e3),
        "naive_length_error_mm_mean": mean_abs("naive_error_mm",
                                               lambda r, sh=sh, L=L: r["shape"] == sh and r["length_mm"] == L * 1e3),
    } for sh, L in CLASSES}
    n_fail = sum(1 for r in rows if "failure" in r)
    class_means = [c["length_error_mm_mean"] for c in per_class.values() if c["length_error_mm_mean"] is not None]
    summary = {
        "iou": float(np.mean([x["iou"] for x in seg_scores])) if seg_scores else None,
        "dice": float(np.mean([x["dice"] for x in seg_scores])) if seg_scores else None,
        "recall": float(np.mean([x["recall"] for x in seg_scores])) if seg_scores else None,
        "length_error_mm_mean": mean_abs("error_mm"),
        "length_error_mm_max_class": max(class_means) if class_means else None,
        "naive_length_error_mm_mean": mean_abs("naive_error_mm"),
        "detect_plan_ms_median": median(lat["fast"]) if lat["fast"] else None,
        "detect_plan_ms_median_float32": median(lat["float32"]) if lat["float32"] else None,
        "detect_plan_ms_median_float32_1thread": median(lat["float32_1thread"]) if lat["float32_1thread"] else None,
        "fast_over_float32": median(ratios) if ratios else None,
        "detect_plan_ms_median_float32_sequential": median(lat["float32_sequential"]) if lat["float32_sequential"]
        else None,
        "pair_parallel_over_sequential": median(par_ratios) if par_ratios else None,
        "trace_plan_ms_median": median(lat_noseg) if lat_noseg else None,
        "cpu_load_1min": float(np.median(load)),
        "segment_gflop_per_image": _gflop(plain) if plain is not None else None,
        "fast_iou": float(np.mean([x["iou"] for x in fast_scores])) if fast_scores else None,
        "fast_dice": float(np.mean([x["dice"] for x in fast_scores])) if fast_scores else None,
        "fast_recall": float(np.mean([x["recall"] for x in fast_scores])) if fast_scores else None,
        "seg_mask_length_error_mm_mean": mean_abs("seg_error_mm"),
        "fast_seg_mask_length_error_mm_mean": mean_abs("fast_seg_error_mm"),
        "threads": len(rows),
        "failures": n_fail,
        **dashed["summary"],
    }
    details = {
        "per_class": per_class,
        "stage_ms_median": {name: {k: median(v) for k, v in st.items()} for name, st in stages.items()},
        "cpu_load_1min_samples": load,
        "timed_samples": [f"{s.shape} {s.length * 1e3:.0f} mm seed {s.seed}" for s in timed],
        "repeats": args.repeats,
        "fast_seg_mask_failures": sum(1 for r in rows if "fast_seg_failure" in r),
        "float32_segmenter": None if plain is None else str(args.model or DEFAULT_MODEL),
        "fast_segmenter": None if fast is None else {"path": fast_path, "dtype": str(fast.dtype)},
        "shipped_segmenter_dtype": None if segmenter is None else str(segmenter.dtype),
        "aligned_only_length_error_mm_mean": mean_abs("aligned_only_error_mm"),
        "seg_mask_length_error_mm_mean": mean_abs("seg_error_mm"),
        "seg_mask_failures": sum(1 for r in rows if "seg_failure" in r),
        "jaw_x_error_deg_max": max((r["jaw_x_error_deg"] for r in rows if "jaw_x_error_deg" in r), default=None),
        "jaw_z_error_deg_max": max((r["jaw_z_error_deg"] for r in rows if "jaw_z_error_deg" in r), default=None),
        "grasp_point_error_mm_max": max((r["grasp_point_error_mm"] for r in rows if "grasp_point_error_mm" in r),
                                        default=None),
        "seeds": f"{HELD_OUT_SEED_START + SEED_OFFSET}…{HELD_OUT_SEED_START + SEED_OFFSET + args.per_class - 1} per class",
        "click_offset_px": 7.07,
        "missing": missing,
        "dashed": dashed["rows"],
        "threads": rows,
        "units": "mm, degrees, ms (report units)",
    }
    out = report("thread", summary, details, None)
    if args.json:
        out["env"] = {**environment(), **cpu_environment()}
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2, default=float))
    return 0


DASHED_SEED_OFFSET = 400


def _gflop(segmenter, shape: tuple[int, int] = (480, 640)) -> float:
    """Floating-point operations (10⁹) of one forward pass of ``segmenter``'s network on an image
    of ``shape`` (torch's FlopCounterMode: 2 per multiply-add of the convolutions)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros((1, 3, *shape), dtype=segmenter.dtype).contiguous(memory_format=torch.channels_last)
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        segmenter.model(x)
    return counter.get_total_flops() / 1e9


def _dashed_threads(n: int, segmenter, start: int | None = None) -> dict:
    """The refusal rate on threads segmented in dashes (see the module docstring); seeds from
    ``start`` (default ``HELD_OUT_SEED_START + DASHED_SEED_OFFSET``)."""
    from core.sim.thread_images import HELD_OUT_SEED_START, dashed_mask, render_thread_sample
    from core.tools.thread3d import detect_and_plan

    start = HELD_OUT_SEED_START + DASHED_SEED_OFFSET if start is None else int(start)
    rows = []
    for i in progress(range(n), desc="dashed threads"):
        seed = start + i
        shape, L = CLASSES[i % len(CLASSES)]
        diameter = 0.0001 + 0.00005 * np.random.default_rng(seed).uniform()
        row = {"seed": seed, "shape": shape, "length_mm": L * 1e3, "diameter_mm": diameter * 1e3}
        s = render_thread_sample(seed, shape=shape, length=L, diameter=diameter, grey=segmenter is not None)
        click = s.tip_left + np.array([5.0, -5.0])
        readings = {"gt": (dashed_mask(s.mask_left, s.index_left, s.curve, s.camera, rng=seed),
                           dashed_mask(s.mask_right, s.index_right, s.curve, s.camera, right=True, rng=seed + 1))}
        if segmenter is not None:
            readings["unet"] = segmenter.pair(s.left, s.right)
        for name, masks in readings.items():
            try:
                d = detect_and_plan(None, None, s.camera, click, masks=masks, seed=seed)
                row[f"{name}_error_mm"] = (d.thread.length - s.length) * 1e3
            except ValueError as e:
                row[f"{name}_refusal"] = str(e)
        rows.append(row)
    summary = {"dashed_threads": n}
    for name in ("gt", "unet"):
        if segmenter is None and name == "unet":
            summary["dashed_unet_refusals"] = None
            continue
        err = [abs(r[f"{name}_error_mm"]) for r in rows if f"{name}_error_mm" in r]
        summary[f"dashed_{name}_refusals"] = sum(1 for r in rows if f"{name}_refusal" in r)
        summary[f"dashed_{name}_length_error_mm_mean"] = float(np.mean(err)) if err else None
    summary["dashed_refusals"] = max(v for k, v in summary.items() if k.endswith("_refusals") and v is not None)
    return {"summary": summary, "rows": rows}
