"""The batch contract between datasets and networks: one dict of tensors per step, keys below.

Every network's `loss(batch)` and the inference `Policy` read these keys; datasets (built from shards, or
synthetic in tests) produce them. B = batch, E = eyes (2: left, right), T = F/T window length.

    global_view  (B, E, 3, G, G) float32 in [0, 1]   the stereo global views (G = profile.global_size)
    fovea        (B, E, 3, F, F) float32 in [0, 1]   the crops around `gaze` (F = the subtask's fovea_size)

A dataset may hand the images over as stored, uint8 in [0, 255]: `to_model(batch, device, reads)` moves a
batch to the device and makes the images float in [0, 1] there, only the keys a network `reads` (a
network's class attribute; all keys when it has none), so no batch pays for an image its network ignores.
    gaze         (B, E, 2) float32                   gaze per eye, normalised image coordinates (below)
    state        (B, 10) float32                     encode10(state7) of the acting arm, normalised
    wrench       (B, T, 12) float32                  F/T window of both arms (WRENCH_CHANNELS), normalised
    action       (B, 7) float32                      action7(state_t, state_t+1) of the acting arm, normalised
    phase        (B,) float32                        1.0 = local action, 0.0 = global action (GraspCap)

Image coordinates: continuous pixels with the origin at the top-left corner of the top-left pixel, x right,
y down (pixel (i, j) covers [i, i+1) × [j, j+1), its centre is at i + 0.5). Normalised coordinates map the
image's full extent to [-1, 1]: n = 2·px / size - 1 (grid_sample's align_corners=False convention), so a
gaze keeps its meaning across the profiles' image sizes. During training the fovea is cropped around the
human's recorded gaze; at run time around the gaze MDN's prediction.

"Normalised" state/action/wrench: (x - mean) / std with the stats in the version's normalization.json
(trainer.normalization).
"""

from __future__ import annotations

GLOBAL_VIEW = "global_view"
FOVEA = "fovea"
GAZE = "gaze"
STATE = "state"
WRENCH = "wrench"
ACTION = "action"
PHASE = "phase"

EYES = ("left", "right")
STATE_DIM = 10  # services.kinematics.state.ENCODE10_NAMES
ACTION_DIM = 7  # services.kinematics.state.STATE7_NAMES
WRENCH_CHANNELS = tuple(
    f"{arm}_{axis}"
    for arm in ("left", "right")
    for axis in ("fx_n", "fy_n", "fz_n", "tx_nm", "ty_nm", "tz_nm")
)

IMAGES = (GLOBAL_VIEW, FOVEA)


def to_model(batch, device, reads=None) -> dict:
    """The batch as networks take it: on `device`, uint8 images as float32 in [0, 1], only `reads`."""
    import torch

    keys = batch.keys() if reads is None else [k for k in reads if k in batch]
    out = {}
    for k in keys:
        v = batch[k]
        if isinstance(v, torch.Tensor):
            v = v.to(device, non_blocking=True)
            if k in IMAGES and v.dtype == torch.uint8:
                v = v.to(torch.float32).div_(255.0)
        out[k] = v
    return out
