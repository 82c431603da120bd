"""decode_view: the same pixels as the implementation that copied every decode to CHW order, on rendered-like
frames at every profile size (DCT-scaled, resized down, resized up), and what its consumers get from it."""

from __future__ import annotations

import numpy as np
import pytest
import simplejpeg
import torch
import torch.nn.functional as F

from trainer.dataset.episode import DatasetError, decode_view


def previous_decode_view(jpeg: bytes, size: int) -> np.ndarray:
    """decode_view before the no-resize path stopped copying (verbatim but for the error type)."""
    rgb = simplejpeg.decode_jpeg(jpeg, colorspace="RGB", min_height=size, min_width=size)
    chw = np.ascontiguousarray(rgb.transpose(2, 0, 1))
    if chw.shape[1:] == (size, size):
        return chw
    t = torch.from_numpy(chw).float()[None]
    if chw.shape[1] < size or chw.shape[2] < size:
        t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False, antialias=False)
    else:
        t = F.interpolate(t, size=(size, size), mode="area")
    return t[0].round().clamp(0, 255).to(torch.uint8).numpy()


def _frames(h: int, w: int, n: int = 4) -> list[np.ndarray]:
    """Smooth shading, edges and sensor-like noise, as a rendered scene has."""
    rng = np.random.default_rng(h * 1000 + w)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    out = []
    for i in range(n):
        base = np.stack([xx / w, yy / h, ((xx + yy + 40 * i) % 64) / 64], axis=-1) * 200
        base[h // 3 : h // 2, w // 4 : w // 2] = (230, 40 + 20 * i, 30)  # a hard-edged object
        noisy = base + rng.normal(0, 6, base.shape)
        out.append(np.clip(noisy, 0, 255).astype(np.uint8))
    return out


def _jpegs(h: int, w: int, subsampling: str = "420") -> list[bytes]:
    return [
        simplejpeg.encode_jpeg(f, quality=90, colorspace="RGB", colorsubsampling=subsampling)
        for f in _frames(h, w)
    ]


@pytest.mark.parametrize("subsampling", ["420", "444"])
@pytest.mark.parametrize("size", [256, 128, 64, 32, 100, 200, 300])
def test_decode_view_gives_the_previous_implementations_pixels(size: int, subsampling: str) -> None:
    for jpeg in _jpegs(256, 256, subsampling):
        got, want = decode_view(jpeg, size), previous_decode_view(jpeg, size)
        assert got.shape == want.shape == (3, size, size) and got.dtype == np.uint8
        assert got.tobytes() == want.tobytes()
        assert np.ascontiguousarray(got).tobytes() == want.tobytes()


@pytest.mark.parametrize("size", [64, 120, 240, 256])
def test_a_non_square_jpeg_decodes_as_before(size: int) -> None:
    for jpeg in _jpegs(240, 320):
        assert decode_view(jpeg, size).tobytes() == previous_decode_view(jpeg, size).tobytes()


def test_what_the_consumers_get_is_unchanged() -> None:
    """The episode's frames array and view_tensor's stack: copies of the decode, the same pixels."""
    jpegs = _jpegs(256, 256)
    frames = np.empty((2, 2, 3, 256, 256), dtype=np.uint8)  # as read_episode fills it
    want = np.empty_like(frames)
    for i in range(2):
        for e in range(2):
            frames[i, e] = decode_view(jpegs[2 * i + e], 256)
            want[i, e] = previous_decode_view(jpegs[2 * i + e], 256)
    assert frames.tobytes() == want.tobytes()
    got = torch.from_numpy(np.stack([decode_view(j, 256) for j in jpegs[:2]])).float().div_(255.0)
    ref = torch.from_numpy(np.stack([previous_decode_view(j, 256) for j in jpegs[:2]])).float().div_(255.0)
    assert torch.equal(got, ref)  # the same values; np.stack keeps the views' (channels-last) strides


def test_each_decode_owns_its_pixels() -> None:
    jpeg = _jpegs(256, 256)[0]
    a, b = decode_view(jpeg, 256), decode_view(jpeg, 256)
    a[:] = 0
    assert b.any() and not np.shares_memory(a, b)


def test_an_undecodable_jpeg_is_a_dataset_error() -> None:
    with pytest.raises(DatasetError, match="undecodable JPEG"):
        decode_view(b"\xff\xd8 not a jpeg", 64)
