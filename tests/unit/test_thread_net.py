"""The fast path's network: the pixel-shuffle U-Net and the transplant of a plain U-Net's levels."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from core.perception.thread_seg import PixelShuffleUNet, build_thread_net, transplant
from core.perception.unet import UNet


def test_pixel_shuffle_unet_maps_every_pixel_to_its_own_logit():
    torch.manual_seed(0)
    net = build_thread_net(base=8, depth=3, space_to_depth=2).eval()
    assert isinstance(net, PixelShuffleUNet) and net.multiple == 16
    x = torch.randn(1, 3, 64, 96)
    y = net(x)
    assert y.shape == (1, 1, 64, 96)
    # the block layout: logit (2i + a, 2j + b) is channel 2a + b of block (i, j)
    inner = net.net(F.pixel_unshuffle(x, 2))
    assert torch.allclose(y[0, 0, 1::2, 0::2], inner[0, 2])
    with pytest.raises(ValueError, match="12 input and 4 output"):
        PixelShuffleUNet(UNet(3, 1, base=8, depth=3), 2)


def test_transplant_keeps_the_plain_networks_lower_levels_and_renews_the_rest():
    torch.manual_seed(1)
    plain = UNet(3, 1, base=8, depth=4, dropout=0.0)
    fast = transplant(plain)
    assert fast.config == {**build_thread_net(base=16, depth=3, space_to_depth=2).config}
    src, dst = plain.state_dict(), fast.net.state_dict()
    copied = 0
    for key, value in dst.items():
        parts = key.split(".")
        if parts[0] == "encoders":
            parts[1] = str(int(parts[1]) + 1)
        k = ".".join(parts)
        if key.startswith("head") or key == "encoders.0.0.weight":
            assert k not in src or src[k].shape != value.shape          # new: 12 raw channels in, 4 logits out
        else:
            assert torch.equal(value, src[k]), key                      # the lower levels, as trained
            copied += 1
    assert copied == len(dst) - 3                                        # all but the first conv and the head
    # the copied levels compute what they computed: the centre of both on the same level-2 features
    plain.eval()
    fast.eval()
    feats = torch.randn(1, 16, 16, 16)
    a = plain.centre(plain.pool(plain.encoders[3](plain.pool(plain.encoders[2](feats)))))
    b = fast.net.centre(fast.net.pool(fast.net.encoders[2](fast.net.pool(fast.net.encoders[1](feats)))))
    assert torch.allclose(a, b)
    with pytest.raises(ValueError, match="factor-2"):
        transplant(plain, 4)


def test_a_stereo_pair_segmented_in_two_threads_gives_the_masks_of_one_after_the_other():
    """ThreadSegmenter.pair runs the two images at once, one torch thread each: the same masks as
    two sequential passes, the caller's torch thread count untouched, and images of two sizes refused."""
    from dataclasses import replace

    import numpy as np

    from core.perception.thread_seg import ThreadSegmenter

    torch.manual_seed(2)
    seg = ThreadSegmenter(model=UNet(3, 1, base=4, depth=2, dropout=0.0).eval(), threshold=0.5)
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(2))
    seg = replace(seg, threshold=float(np.median(seg.probabilities(left))))   # a mask of about half the pixels
    before = torch.get_num_threads()
    ml, mr = seg.pair(left, right)
    sl, sr = replace(seg, parallel_pair=False).pair(left, right)
    assert np.array_equal(ml, sl) and np.array_equal(mr, sr) and ml.any() and not ml.all()
    assert not np.array_equal(ml, mr)                                 # each image got its own mask
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="differ in size"):
        seg.pair(left, right[:32])
