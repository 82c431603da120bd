"""Foveation: the fovea is the square crop of the view around the gaze, per eye (paper: 128×128 from the
256×256 global view; a profile may cut it from a sharper view than the global one, trainer.profiles). A
plain integer crop, not differentiable and not interpolated, so the fovea's pixels are exactly the view's.

Pixel convention (trainer.batch): continuous px, origin at the top-left corner of the top-left pixel; gaze
in normalised coordinates n = 2·px/size - 1. The pixel the gaze falls in, floor(gaze_px), lands at index
F // 2 of the crop (the centre pixel for odd F, the lower-right of the four centre pixels for even F): the
crop's top-left pixel is floor(gaze_px) - F // 2, clamped to [0, size - F], so a gaze near a border gives
a crop flush with that border (the gaze is then off-centre).

    foveate(view (B, E, C, H, W), gaze (B, E, 2)) → (B, E, C, F, F)
    global_from_view(view (..., C, V, V), G) → (..., C, G, G)   area average by the integer factor V/G
"""

from __future__ import annotations

import torch


def normalised_from_px(px: torch.Tensor, size: int) -> torch.Tensor:
    return 2.0 * px / size - 1.0


def px_from_normalised(gaze: torch.Tensor, size: int) -> torch.Tensor:
    return (gaze + 1.0) * (size / 2.0)


def crop_origin_px(gaze: torch.Tensor, image_hw: tuple[int, int], fovea_size: int) -> torch.Tensor:
    """(..., 2) normalised gaze → (..., 2) int64 top-left (x0, y0) of the fovea, clamped inside the image."""
    h, w = image_hw
    if fovea_size > min(h, w):
        raise ValueError(f"fovea {fovea_size} px does not fit in a {h}×{w} image")
    x = px_from_normalised(gaze[..., 0], w)
    y = px_from_normalised(gaze[..., 1], h)
    x0 = (torch.floor(x).long() - fovea_size // 2).clamp(0, w - fovea_size)
    y0 = (torch.floor(y).long() - fovea_size // 2).clamp(0, h - fovea_size)
    return torch.stack([x0, y0], dim=-1)


def foveate(global_view: torch.Tensor, gaze: torch.Tensor, fovea_size: int) -> torch.Tensor:
    """Crop each eye's fovea: (B, E, C, H, W) and (B, E, 2) → (B, E, C, F, F), same dtype as the view."""
    b, e, c, h, w = global_view.shape
    if gaze.shape != (b, e, 2):
        raise ValueError(f"gaze shape {tuple(gaze.shape)} does not match views {tuple(global_view.shape)}")
    origin = crop_origin_px(gaze.to(torch.float32), (h, w), fovea_size).reshape(b * e, 2)  # (BE, 2)
    offsets = torch.arange(fovea_size, device=global_view.device)
    rows = origin[:, 1:2] + offsets  # (BE, F)
    cols = origin[:, 0:1] + offsets  # (BE, F)
    flat = global_view.reshape(b * e, c, h, w).permute(0, 2, 3, 1)  # (BE, H, W, C)
    idx = torch.arange(b * e, device=global_view.device)[:, None, None]
    crops = flat[idx, rows[:, :, None], cols[:, None, :]]  # (BE, F, F, C)
    return crops.permute(0, 3, 1, 2).reshape(b, e, c, fovea_size, fovea_size)


def global_from_view(view: torch.Tensor, global_size: int) -> torch.Tensor:
    """The global view from a larger square view: (..., C, V, V) → (..., C, G, G), each pixel the mean of
    a (V/G)² block (an area resize by an integer factor). Float in, float out; the view itself when V = G."""
    v = view.shape[-1]
    if v == global_size:
        return view
    if v % global_size:
        raise ValueError(f"a {v} px view does not reduce to {global_size} px by an integer factor")
    lead = view.shape[:-3]
    flat = view.reshape(-1, *view.shape[-3:])
    return torch.nn.functional.avg_pool2d(flat, v // global_size).reshape(
        *lead, view.shape[-3], global_size, global_size
    )
