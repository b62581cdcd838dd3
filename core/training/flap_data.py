"""Data for the flap U-Net: folders of image/mask pairs, and rendered, domain-randomised scenes.

A *flap folder* is ``DIR/images/*`` and ``DIR/masks/*`` with matching file stems (png, jpg or
gif). Images are what the network reads, colour depth maps (DM, paper 003 §II-A; e.g. FlapNet's,
or the ones :func:`render_folder` writes); masks are grey or colour, a pixel is flap where its
grey level is > 127.

Rendered training data (paper 003 §II-B/C, with the simulator in place of the cadaver video):
scene ``i`` of a set is ``sample_flap_scene(numpy.random.default_rng(seed + i))`` — flap shape,
size, placement, colour, lighting, background texture and a tool in view drawn at random —
rendered as a stereo pair (in 8 % of the scenes the flap is moved out of view, see
:func:`scene_spec`); its DM goes through the same SGBM pipeline as at run time and its
mask is the simulator's ground-truth ``frame.mask("flap")``. A *flap-free* scene of a seed is the
same scene with no flap at all (:func:`scene_spec` with ``flap_free=True``; files ``free-<seed>``):
what a detector must answer "no flap" to. Seeds 9001…9200 are the held-out evaluation scenes
(``assent eval flap --scenes 200 --seed 9001``), 9201…9400 the held-out flap-free ones
(``--flap-free 100 --flap-free-seed 9201``); 80001…80200 and 81001…81150 the fresh held-out
sets, mixed and flap-free, that scored the instrument cue and the relief rule chosen on
development seeds (issue 16): training refuses all four.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from core.bench.common import progress
from core.geometry.camera import StereoFrame
from core.perception.stereo import StereoConfig, colour_depth_map, compute_disparity

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".gif")
#: scene seeds reserved for held-out evaluation (mixed scenes; flap-free scenes)
HELD_OUT_SEEDS = range(9001, 9201)
HELD_OUT_FLAP_FREE_SEEDS = range(9201, 9401)
#: the fresh held-out sets that scored the instrument cue and the 3 mm relief rule once (issue 16;
#: models/flap_unet.md): mixed scenes, flap-free scenes
FRESH_HELD_OUT_SEEDS = range(80001, 80201)
FRESH_HELD_OUT_FLAP_FREE_SEEDS = range(81001, 81151)
#: fraction of rendered scenes whose flap is out of view
NO_FLAP_FRACTION = 0.08


def _files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise ValueError(f"missing folder {folder}")
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
            if p.stem in out:
                raise ValueError(f"two files with stem {p.stem!r} in {folder}: {out[p.stem].name}, {p.name}")
            out[p.stem] = p
    return out


def find_pairs(data_dir: str | Path, stems: list[str] | None = None) -> list[tuple[Path, Path]]:
    """``(image, mask)`` paths of a flap folder, sorted by stem; every image needs its mask.

    ``stems`` picks those items only (each must be there).
    """
    data_dir = Path(data_dir)
    images, masks = _files(data_dir / "images"), _files(data_dir / "masks")
    if stems is not None:
        absent = [s for s in stems if s not in images]
        if absent:
            raise ValueError(f"{len(absent)} requested image(s) not in {data_dir / 'images'}: {', '.join(absent[:5])}")
        images = {s: images[s] for s in stems}
    if not images:
        raise ValueError(f"no png/jpg/gif images in {data_dir / 'images'}")
    missing = sorted(set(images) - set(masks))
    if missing:
        raise ValueError(f"{len(missing)} image(s) in {data_dir / 'images'} have no mask with the same stem "
                         f"in {data_dir / 'masks'}: {', '.join(missing[:5])}")
    return [(images[s], masks[s]) for s in sorted(images)]


def read_image(path: Path) -> np.ndarray:
    """H×W×3 uint8 RGB (first frame of a gif)."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def read_mask(path: Path) -> np.ndarray:
    """H×W bool: grey level > 127 is flap."""
    with Image.open(path) as im:
        return np.asarray(im.convert("L")) > 127


def load_folder(data_dir: str | Path, input_size: tuple[int, int],
                stems: list[str] | None = None) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """A flap folder (or the ``stems`` of it) at the network's ``input_size = (w, h)``.

    Returns images N×h×w×3 uint8, mask fractions N×h×w float32 in [0, 1] (area-resized), stems.
    """
    pairs = find_pairs(data_dir, stems)
    X = np.empty((len(pairs), input_size[1], input_size[0], 3), np.uint8)
    Y = np.empty((len(pairs), input_size[1], input_size[0]), np.float32)
    for k, (ip, mp) in enumerate(progress(pairs, f"loading {Path(data_dir).name}")):
        img, mask = read_image(ip), read_mask(mp)
        if img.shape[:2] != mask.shape:
            raise ValueError(f"{ip.name} is {img.shape[1]}×{img.shape[0]} but its mask {mp.name} is "
                             f"{mask.shape[1]}×{mask.shape[0]}")
        X[k] = cv2.resize(img, input_size, interpolation=cv2.INTER_AREA)
        Y[k] = cv2.resize(mask.astype(np.float32), input_size, interpolation=cv2.INTER_AREA)
    return X, Y, [ip.stem for ip, _ in pairs]


def scene_spec(seed: int, flap_free: bool = False):
    """The randomised scene of one seed: ``sample_flap_scene(default_rng(seed))``; then, with
    probability ``NO_FLAP_FRACTION`` (the next draw of that generator), the same scene with its
    flap moved out of view, so that the network also learns to answer "no flap".
    ``flap_free``: the same scene with no flap at all (background, and the tool where it is in view)."""
    from core.sim.scenes import replace, sample_flap_scene

    rng = np.random.default_rng(seed)
    spec = sample_flap_scene(rng)
    if flap_free:
        return replace(spec, name="random-flap-free", flap=None)
    if rng.random() < NO_FLAP_FRACTION:
        spec = replace(spec, name="random-no-flap", flap=replace(spec.flap, root_xy=(1.0, 1.0)))
    return spec


def render_scene(seed: int, flap_free: bool = False) -> StereoFrame:
    """The randomised flap scene of one seed (``sample_flap_scene`` + ``StereoRenderer``; see :func:`scene_spec`)."""
    from core.sim.render import StereoRenderer

    renderer = StereoRenderer(scene_spec(seed, flap_free))
    try:
        return renderer.render()
    finally:
        renderer.close()


def render_frames(seeds: range, desc: str = "rendering flap scenes",
                  flap_free: bool = False) -> Iterator[tuple[int, StereoFrame]]:
    """``(seed, frame)`` for each seed, with a progress bar."""
    for seed in progress(seeds, desc, total=len(seeds)):
        yield seed, render_scene(seed, flap_free)


def check_training_seeds(seeds: range) -> None:
    """Refuse training seeds that are held out (mixed or flap-free evaluation scenes)."""
    for held, what in ((HELD_OUT_SEEDS, "held-out evaluation"), (HELD_OUT_FLAP_FREE_SEEDS, "held-out flap-free"),
                       (FRESH_HELD_OUT_SEEDS, "fresh held-out"),
                       (FRESH_HELD_OUT_FLAP_FREE_SEEDS, "fresh held-out flap-free")):
        overlap = set(seeds) & set(held)
        if overlap:
            raise ValueError(f"training seeds {seeds.start}…{seeds.stop - 1} overlap the {what} "
                             f"seeds {held.start}…{held.stop - 1} (e.g. {min(overlap)})")


def seed_stems(seeds: range, flap_free: bool = False) -> list[str]:
    """File stems of rendered scenes: the seed, five digits (``free-`` before it for flap-free scenes)."""
    return [f"{'free-' if flap_free else ''}{s:05d}" for s in seeds]


def render_folder(out_dir: str | Path, seeds: range, stereo: StereoConfig, flap_free: bool = False) -> Path:
    """Render the scenes of ``seeds`` into a flap folder of DMs and masks (skips those there).

    Next to ``images/`` (DM) and ``masks/`` it keeps ``disparity/`` (SGBM's 16-bit fixed point,
    d·16, 0 = invalid) and ``left/`` (the left image, jpg) so the DM can be re-coloured or other
    inputs tried without rendering again. Files are named by seed, so one folder (per stereo
    setting, see :func:`cache_folder`) holds training and held-out scenes apart by seed.
    """
    out_dir = Path(out_dir)
    for sub in ("images", "masks", "disparity", "left"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    (out_dir / "source.json").write_text(json.dumps(
        {"files": "<seed:05d>.*, scene = sample_flap_scene(numpy.random.default_rng(seed)); "
                  "free-<seed:05d>.*: the same scene without its flap",
         "stereo": asdict(stereo), "focal_baseline_px_m": _scene_focal_baseline(),
         "generator": "core.sim.scenes.sample_flap_scene + core.sim.render.StereoRenderer"}, indent=2))
    todo = [(s, n) for s, n in zip(seeds, seed_stems(seeds, flap_free))
            if not (out_dir / "masks" / f"{n}.png").exists()]
    for seed, name in progress(todo, f"rendering scenes into {out_dir}", total=len(todo)):
        frame = render_scene(seed, flap_free)
        d = compute_disparity(frame.left, frame.right, frame.camera, stereo)
        dm = colour_depth_map(d, frame.camera, stereo)
        Image.fromarray(dm).save(out_dir / "images" / f"{name}.png")
        d16 = np.where(np.isfinite(d), np.clip(np.rint(d * 16), 1, 65535), 0).astype(np.uint16)
        cv2.imwrite(str(out_dir / "disparity" / f"{name}.png"), d16)
        Image.fromarray(frame.left).save(out_dir / "left" / f"{name}.jpg", quality=92)
        Image.fromarray((frame.mask("flap") * 255).astype(np.uint8)).save(out_dir / "masks" / f"{name}.png")
    return out_dir


def _scene_focal_baseline() -> float:
    from core.sim.scenes import CameraSpec

    return CameraSpec().fx * CameraSpec().baseline


def read_disparity(data_dir: str | Path, stem: str) -> np.ndarray | None:
    """``DIR/disparity/<stem>.png`` (16-bit, d·16, 0 = invalid) as px with NaN for invalid, or None."""
    path = Path(data_dir) / "disparity" / f"{stem}.png"
    if not path.is_file():
        return None
    d16 = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d16 is None or d16.dtype != np.uint16:
        raise ValueError(f"{path} is not a 16-bit disparity image (d·16, 0 = invalid)")
    return np.where(d16 > 0, d16.astype(np.float32) / 16.0, np.nan).astype(np.float32)


def source_focal_baseline(data_dir: str | Path) -> float | None:
    """f·b (px·m) of the camera a flap folder was recorded with (``source.json``'s
    ``focal_baseline_px_m``), or None when the folder does not say."""
    path = Path(data_dir) / "source.json"
    if not path.is_file():
        return None
    value = json.loads(path.read_text()).get("focal_baseline_px_m")
    return None if value is None else float(value)


def cache_folder(root: str | Path, stereo: StereoConfig) -> Path:
    """``root/flap-<hash of the stereo settings>``: rendered scenes for one DM recipe."""
    key = hashlib.sha256(json.dumps(asdict(stereo), sort_keys=True).encode()).hexdigest()[:8]
    return Path(root) / f"flap-{key}"
