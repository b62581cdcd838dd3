"""Rendered thread images for training and evaluation, cached on disk (git-ignored ``datasets/``).

Seed ranges (no overlap, so evaluation is held out):
* labelled training images: seeds ``LABELLED_START + i`` (0, 1, …);
* unlabelled training images: seeds ``UNLABELLED_START + i`` (100 000, …) — only their images are
  ever read; their masks are not stored;
* held-out evaluation: seeds from ``core.sim.thread_images.HELD_OUT_SEED_START`` (1 000 000) on;
* validation (choosing the decision threshold and the minimum component size after training, and
  comparing training options): seeds ``VALIDATION_START + i`` (1 500 000, …) — held out from
  training, and never used for the figures reported as held-out (1 000 000 – 1 000 999; the
  thread bench uses 1 000 200 on, the model test 2 000 000 on).
Each seed gives the left image of :func:`render_random_thread_sample` (shape and 110/190 mm
length drawn from the seed).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from core.sim.thread_images import HELD_OUT_SEED_START, TISSUES, check_tissues, render_random_thread_sample

LABELLED_START = 0
UNLABELLED_START = 100_000
EVAL_START = HELD_OUT_SEED_START
VALIDATION_START = 1_500_000
VALIDATION_END = 2 * HELD_OUT_SEED_START  # the model test's seeds start here
DEFAULT_CACHE = Path(os.environ.get("ASSENT_DATASETS", "datasets")) / "thread"


GREY_DIAMETER = (0.0001, 0.00015)   # m: a grey render's thread, 1–2 px wide (at the resolution limit)


def grey_diameter(seed: int) -> float:
    """The thread diameter of seed ``seed``'s grey render (a fixed draw in :data:`GREY_DIAMETER`)."""
    return float(np.random.default_rng([int(seed), 3]).uniform(*GREY_DIAMETER))


def load_image(seed: int, *, labelled: bool, cache: Path = DEFAULT_CACHE, low_contrast: bool = False,
               tissues: tuple[str, ...] | None = None, grey: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """(H×W×3 uint8 left image, H×W bool mask or None for an unlabelled image), rendered once.
    ``low_contrast``: the seed's scene on a tissue of nearly the thread's colour (the generator's
    training-data option); ``tissues``: the seed's scene on one of those background kinds (the
    generator's option); ``grey``: the seed's scene grey on grey with a 0.10–0.15 mm thread
    (:func:`grey_diameter`: 1–2 px, at the resolution limit); each cached apart."""
    cache = Path(cache)
    name = f"{seed}.lc" if low_contrast else f"{seed}"
    if grey:
        name += ".grey"
    if tissues is not None:
        name += ".t-" + "-".join(k for k in TISSUES if k in tissues)
    path = cache / f"{name}.npz"
    if path.exists():
        with np.load(path) as z:
            image = z["left"]
            mask = z["mask"] if (labelled and "mask" in z.files) else None
        if not labelled or mask is not None:
            return image, mask
    s = render_random_thread_sample(int(seed), low_contrast=low_contrast, tissues=tissues, grey=grey,
                                    diameter=grey_diameter(seed) if grey else None)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".{name}.{os.getpid()}.npz"
    if labelled:
        np.savez_compressed(tmp, left=s.left, mask=s.mask_left)
    else:
        np.savez_compressed(tmp, left=s.left)
    os.replace(tmp, path)
    return s.left, (s.mask_left if labelled else None)


_SAMPLE_ARRAYS = ("left", "right", "mask_left", "mask_right", "curve", "normals", "tip_left", "tip_right",
                  "index_left", "index_right", "crossings")


def load_sim_frame(seed: int, *, cache: Path = DEFAULT_CACHE):
    """The pybullet thread world's frame of ``seed`` with its ground truth
    (:func:`core.sim.thread_world_frames.render_thread_frame`: a
    :class:`~core.sim.thread_images.ThreadSample`), rendered once and cached (``sim/SEED.npz``)."""
    from core.geometry.camera import StereoCameraModel
    from core.sim.thread_images import ThreadSample

    path = Path(cache) / "sim" / f"{int(seed)}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in _SAMPLE_ARRAYS}
            meta = {k: z[k].item() for k in ("seed", "shape", "length", "diameter", "tissue")}
            cam = StereoCameraModel(**{k: z["camera_" + k].item() for k in
                                       ("width", "height", "fx", "fy", "cx", "cy", "baseline")})
            distractors = tuple(str(x) for x in z["distractors"])
        return ThreadSample(camera=cam, distractors=distractors, **arrays, **meta)
    from core.sim.thread_world_frames import render_thread_frame

    s = render_thread_frame(int(seed))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{seed}.{os.getpid()}.npz")
    np.savez_compressed(tmp, **{k: getattr(s, k) for k in _SAMPLE_ARRAYS},
                        **{k: np.array(getattr(s, k)) for k in ("seed", "shape", "length", "diameter", "tissue")},
                        **{"camera_" + k: np.array(v) for k, v in s.camera.to_dict().items()},
                        distractors=np.array(s.distractors, dtype=str))
    os.replace(tmp, path)
    return s


def parse_tissues(text: str | None) -> tuple[str, ...] | None:
    """``"mucosa,muscle"`` → ``("mucosa", "muscle")``; None or ``""`` → None (all kinds)."""
    if not text:
        return None
    return check_tissues(k.strip() for k in text.split(",") if k.strip())


def is_low_contrast(seed: int, fraction: float) -> bool:
    """Whether training seed ``seed`` is rendered low-contrast when a ``fraction`` of them are
    (a fixed draw per seed, so the set grows with the fraction)."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"the low-contrast fraction is a probability in [0, 1], got {fraction}")
    return bool(np.random.default_rng([int(seed), 13]).random() < fraction)


def is_grey(seed: int, fraction: float) -> bool:
    """Whether training seed ``seed`` also has a grey render when a ``fraction`` of them do (a fixed
    draw per seed, as :func:`is_low_contrast`)."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"the grey fraction is a probability in [0, 1], got {fraction}")
    return bool(np.random.default_rng([int(seed), 19]).random() < fraction)


def seeds(kind: str, n: int) -> list[int]:
    """The first ``n`` seeds of ``kind`` ∈ {"labelled", "unlabelled", "eval", "validation"}."""
    start = {"labelled": LABELLED_START, "unlabelled": UNLABELLED_START, "eval": EVAL_START,
             "validation": VALIDATION_START}[kind]
    if n < 0:
        raise ValueError(f"number of images must be ≥ 0, got {n}")
    if kind == "validation" and start + n > VALIDATION_END:
        raise ValueError(f"at most {VALIDATION_END - VALIDATION_START} validation images")
    if kind in ("labelled", "unlabelled") and n > UNLABELLED_START:
        raise ValueError(f"at most {UNLABELLED_START} {kind} images")
    return list(range(start, start + n))


if __name__ == "__main__":  # python -m core.training.thread_data: pre-render the default sets
    import sys

    from tqdm import tqdm

    counts = dict(labelled=60, unlabelled=480, eval=100)
    for kind in sys.argv[1:] or ["labelled", "unlabelled", "eval"]:
        for seed in tqdm(seeds(kind, counts[kind]), desc=kind):
            load_image(seed, labelled=kind != "unlabelled")
