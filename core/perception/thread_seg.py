"""Suture-thread segmentation with the shipped U-Net (paper 002 §III-B).

``segment_thread(image)`` returns the H×W bool thread mask of an RGB image at full resolution:
the image (scaled to [−0.5, 0.5]) is reflect-padded to a multiple of 2**depth, the network's
sigmoid probability is cut at the threshold stored with the weights, the padding is cropped off,
and groups of fewer than ``min_component_px`` pixels are dropped, a group being the pixels
within ``link_px`` of each other (both stored with the weights too). A suture thread is one long
curve — on low-contrast tissue found in fragments with short gaps, which stay together — so what
the network finds in small isolated blobs is a vessel or a glint. The three numbers are chosen
by ``assent train thread`` on validation seeds, never on held-out ones
(``core.training.thread_eval.select_postprocessing``). ``segment_pair`` / ``ThreadSegmenter.pair``
segment a stereo pair.

For speed the network runs with its BatchNorms folded into the convolutions, channels-last (what
oneDNN's CPU convolutions are fastest on) and, where the CPU computes bfloat16 natively (AMX /
AVX-512 BF16, as the machine Assent is benchmarked on), in bfloat16: about half float32's time
there (`assent bench thread`'s stage times), with held-out figures within 0.0005 of float32's
(see the card).
``precision="float32"`` (or ``ASSENT_THREAD_PRECISION=float32``) forces float32. The network is
the EMA teacher trained by ``assent train thread`` (``models/thread_unet.pt``, card
``models/thread_unet.md``); it is loaded once, on first use.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from core.perception.unet import UNet, fold_batchnorm, load_unet

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "thread_unet.pt"
#: The lean network of the fast path (a pixel-shuffle U-Net distilled from the shipped one; see its card).
FAST_MODEL = Path(__file__).resolve().parents[2] / "models" / "thread_unet_fast.pt"


class PixelShuffleUNet(nn.Module):
    """A U-Net run on the image's r×r pixel blocks: ``pixel_unshuffle`` turns the H×W×3 input into
    H/r×W/r×3r² (lossless: every pixel is still there, as a channel), the U-Net maps that to r²
    logits per block, and ``pixel_shuffle`` lays them back out as one full-resolution logit per
    pixel. No convolution runs at full resolution — on a CPU without AMX the few-channel
    full-resolution layers of the plain U-Net take about half its time (memory-bound), which is
    what this network saves."""

    def __init__(self, net: UNet, factor: int = 2) -> None:
        super().__init__()
        if factor < 2:
            raise ValueError(f"the block factor must be ≥ 2, got {factor}")
        if net.config["in_channels"] != 3 * factor**2 or net.config["out_channels"] != factor**2:
            raise ValueError(f"a factor-{factor} pixel-shuffle U-Net needs {3 * factor**2} input and "
                             f"{factor**2} output channels, got {net.config}")
        self.net = net
        self.factor = factor

    @property
    def config(self) -> dict:
        return {**self.net.config, "space_to_depth": self.factor}

    @property
    def multiple(self) -> int:
        return self.factor * self.net.multiple

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pixel_shuffle(self.net(F.pixel_unshuffle(x, self.factor)), self.factor)


def transplant(plain: UNet, factor: int = 2) -> PixelShuffleUNet:
    """A :class:`PixelShuffleUNet` on ``factor``×``factor`` blocks that keeps a trained plain U-Net's
    lower levels: the plain network's levels below full resolution (encoders 2…, centre, their
    up-convolutions and decoders) have exactly the widths of a pixel-shuffle U-Net with twice the
    base and one level fewer, so their weights are copied; only the first convolution (which now
    reads 3·factor² raw channels instead of the full-resolution features) and the head (factor²
    logits per block) start afresh. Factor 2 only (one level removed)."""
    if factor != 2:
        raise ValueError("a plain U-Net transplants into a factor-2 pixel-shuffle U-Net only")
    cfg = plain.config
    if cfg["depth"] < 2 or cfg["out_channels"] != 1 or cfg["in_channels"] != 3:
        raise ValueError(f"cannot transplant a {cfg} network")
    net = UNet(12, 4, base=2 * cfg["base"], depth=cfg["depth"] - 1, dropout=0.0,
               decoder_convs=cfg["decoder_convs"])
    src = plain.state_dict()
    dst = net.state_dict()
    for key in dst:
        parts = key.split(".")
        if parts[0] == "encoders":
            parts[1] = str(int(parts[1]) + 1)            # the plain network's next level down
        elif parts[0] == "head":
            continue
        k = ".".join(parts)
        if k in src and src[k].shape == dst[key].shape:
            dst[key] = src[k].clone()
    net.load_state_dict(dst)
    return PixelShuffleUNet(net, factor)


def build_thread_net(*, base: int = 8, depth: int = 4, space_to_depth: int = 1) -> nn.Module:
    """The thread network of ``assent train thread``: the plain one-channel U-Net, or with
    ``space_to_depth`` = r ≥ 2 its :class:`PixelShuffleUNet` on r×r blocks."""
    if space_to_depth <= 1:
        return UNet(3, 1, base=base, depth=depth, dropout=0.0)
    r = space_to_depth
    return PixelShuffleUNet(UNet(3 * r * r, r * r, base=base, depth=depth, dropout=0.0), r)


def image_tensor(images: np.ndarray) -> torch.Tensor:
    """H×W×3 uint8 image, B×H×W×3 uint8, or B×H×W×3 floats in [0, 1] → B×3×H×W network input."""
    x = np.asarray(images)
    if x.dtype == np.uint8:
        x = x.astype(np.float32) / 255.0
    if x.ndim == 3:
        x = x[None]
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32)) - 0.5


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be H×W×3 uint8 RGB, got shape {image.shape} dtype {image.dtype}")
    if min(image.shape[:2]) < 16:
        raise ValueError(f"image too small to segment: {image.shape[:2]}")
    return image


@dataclass(frozen=True, kw_only=True)
class ThreadSegmenter:
    """A thread U-Net (eval mode, BatchNorm folded, in ``dtype``), its decision (threshold, group
    filter) and the metadata saved with it."""

    model: nn.Module
    threshold: float = 0.5
    min_component_px: int = 0
    link_px: int = 0
    dtype: torch.dtype = torch.float32
    metadata: dict = field(default_factory=dict)
    threads: int | None = None   #: torch intra-op threads for the forward pass (None: the process's setting)
    parallel_pair: bool = True   #: :meth:`pair` runs the two images at once, one torch thread each (≥ 2 CPUs)

    def probabilities(self, image: np.ndarray) -> np.ndarray:
        """H×W float32 thread probability of an H×W×3 uint8 RGB image."""
        image = _check_image(image)
        H, W = image.shape[:2]
        m = self.model.multiple
        ph, pw = (-H) % m, (-W) % m
        padded = np.pad(image, ((0, ph), (0, pw), (0, 0)), mode="reflect") if (ph or pw) else image
        saved = torch.get_num_threads()
        if self.threads:
            torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                x = image_tensor(padded).to(self.dtype).contiguous(memory_format=torch.channels_last)
                p = torch.sigmoid(self.model(x).float())[0, 0, :H, :W]
        finally:
            if self.threads:
                torch.set_num_threads(saved)
        return p.numpy()

    def mask(self, probability: np.ndarray) -> np.ndarray:
        """The decision: probability ≥ threshold, groups under ``min_component_px`` dropped."""
        return drop_small_components(probability >= self.threshold, self.min_component_px, self.link_px)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return self.mask(self.probabilities(image))

    def pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bool thread masks of a stereo pair. With ``parallel_pair`` and two CPUs or more the two
        images run at the same time in two threads, each forward pass on one torch thread: the
        convolutions then never wait for each other's intra-op threads (on 2 loaded AVX2 cores two
        threads per image took 5× as long as this, `docs/thread_grasp.md`); the masks are the same
        (float rounding of the same operations). Otherwise one image after the other (a batch of
        two is slower than two single passes on 2 cores)."""
        if np.shape(left) != np.shape(right):
            raise ValueError(f"images differ in size: {np.shape(left)} and {np.shape(right)}")
        if not self.parallel_pair or (os.cpu_count() or 1) < 2:
            return self(left), self(right)
        from concurrent.futures import ThreadPoolExecutor

        one = replace(self, threads=1)          # torch's thread count is per calling thread
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="thread-seg") as pool:
            ml, mr = pool.submit(one, left), pool.submit(one, right)
            return ml.result(), mr.result()


def drop_small_components(mask: np.ndarray, min_px: int, link_px: int = 0) -> np.ndarray:
    """``mask`` without its groups of fewer than ``min_px`` pixels. A group is an 8-connected
    component of the mask dilated by ``link_px`` (a (2·link_px + 1)² square), so the fragments of a
    thread broken by gaps of up to about 2·link_px pixels count together; sizes are counted in
    the mask's own pixels and the mask itself is never grown."""
    if min_px <= 1:
        return mask
    m = mask.astype(np.uint8)
    grouped = cv2.dilate(m, np.ones((2 * link_px + 1,) * 2, np.uint8)) if link_px > 0 else m
    n, labels = cv2.connectedComponents(grouped, connectivity=8)
    size = np.bincount(labels[mask], minlength=n)
    keep = size >= min_px
    keep[0] = False
    return mask & keep[labels]


def native_bfloat16() -> bool:
    """Whether this CPU runs oneDNN's bfloat16 convolutions natively (AMX or AVX-512 BF16)."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def load_thread_segmenter(path: str | Path = DEFAULT_MODEL, precision: str = "auto") -> ThreadSegmenter:
    """Load weights written by ``assent train thread``. ``precision``: "auto" (bfloat16 where the
    CPU has it natively and ``ASSENT_THREAD_PRECISION`` is not "float32"), "float32" or "bfloat16"."""
    if precision == "auto":
        precision = ("bfloat16" if native_bfloat16() and os.environ.get("ASSENT_THREAD_PRECISION") != "float32"
                     else "float32")
    if precision not in ("float32", "bfloat16"):
        raise ValueError(f"precision must be 'auto', 'float32' or 'bfloat16', got {precision!r}")
    dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no thread U-Net at {path} (train one with `assent train thread`)")
    model, meta = load_unet(path)
    r = int(meta.get("space_to_depth", 1))
    if model.config["out_channels"] != r * r or model.config["in_channels"] != 3 * r * r:
        raise ValueError(f"{path} is not a one-channel thread model")
    model = fold_batchnorm(model)
    if r > 1:
        model = PixelShuffleUNet(model, r).eval()
    model = model.to(dtype=dtype, memory_format=torch.channels_last)
    return ThreadSegmenter(model=model, threshold=float(meta.get("threshold", 0.5)),
                           min_component_px=int(meta.get("min_component_px", 0)), link_px=int(meta.get("link_px", 0)),
                           dtype=dtype, metadata=meta)


def load_fast_segmenter(precision: str = "auto") -> ThreadSegmenter:
    """The fast path's segmenter: ``models/thread_unet_fast.pt`` when it ships (a lean network that
    passed the card's non-inferiority rule), else the shipped U-Net; bfloat16 where the CPU runs
    it natively (``precision`` as in :func:`load_thread_segmenter`). On a CPU of two cores or fewer
    its forward pass runs on one torch thread: there the simulator, the renderer and the server
    share the cores, and two intra-op threads that wait for each other took 3× as long as one
    under a load of 8 (`assent bench thread`, ``detect_plan_ms_median_float32_1thread``)."""
    seg = load_thread_segmenter(FAST_MODEL if FAST_MODEL.exists() else DEFAULT_MODEL, precision)
    return replace(seg, threads=1) if (os.cpu_count() or 1) <= 2 else seg


@lru_cache(maxsize=1)
def _default_segmenter() -> ThreadSegmenter:
    return load_thread_segmenter(DEFAULT_MODEL)


def segment_thread(image: np.ndarray, segmenter: ThreadSegmenter | None = None) -> np.ndarray:
    """H×W bool thread mask of an H×W×3 uint8 RGB image (the shipped model unless one is given)."""
    return (segmenter or _default_segmenter())(image)


def segment_pair(left: np.ndarray, right: np.ndarray, segmenter: ThreadSegmenter | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Bool thread masks of a stereo pair (the shipped model unless one is given)."""
    return (segmenter or _default_segmenter()).pair(left, right)
