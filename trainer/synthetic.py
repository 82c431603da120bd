"""Synthetic, learnable steps in the batch contract (trainer.batch), for tests and for checking a machine.

Each step's stereo global view is dim noise with one bright square (the "target") at a random place; the
right eye sees it shifted left by a small disparity. The recorded gaze looks at the square with a random
offset, so inside the fovea the square sits off-centre by that offset. The targets are fixed linear
functions of what each network can see, so every network can drive its loss far below the variance:

    gaze_mdn       gaze = the square's centre per eye + offset (the MDN sees the square)
    global_action  action = A·[offset, state]              local_action  action = A·offset
    classifier     phase = |offset| < threshold (square near the fovea's centre = "local")
    force_net      action = A·[offset, window mean of wrench]
    no_gaze        action = A·[square centre, state]

Run it as a training job (the DDP check: `torchrun --nproc_per_node 2 -m trainer.synthetic ...`):

    python -m trainer.synthetic --network global_action --profile smoke --samples 256 --out DIR

which trains the network at the profile's sizes and writes DIR/result.json (rank 0 only).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch.utils.data import Dataset

from trainer import batch as K
from trainer.networks.foveation import foveate, px_from_normalised


class SyntheticSteps(Dataset):
    """`n` steps for `target` (a network kind) at the given sizes; each item is one step's dict.

    `seed` draws the steps, `map_seed` the linear map A: a validation set takes another seed, the same A."""

    def __init__(
        self,
        n: int,
        *,
        target: str = "global_action",
        global_size: int = 32,
        fovea_size: int = 16,
        window: int = 8,
        seed: int = 0,
        map_seed: int = 0,
    ) -> None:
        g = torch.Generator().manual_seed(seed)
        rand = lambda *shape: torch.rand(*shape, generator=g)  # noqa: E731
        side = max(2, global_size // 8)
        centre = rand(n, 2) * 1.2 - 0.6  # (n, 2) normalised, left eye
        disparity = 0.1
        centres = torch.stack([centre, centre - torch.tensor([disparity, 0.0])], dim=1)  # (n, E, 2)
        views = rand(n, 2, 3, global_size, global_size) * 0.2
        px = px_from_normalised(centres, global_size).long()  # (n, E, 2) square centre, px
        for i in range(n):
            for e in range(2):
                x0 = int(px[i, e, 0].clamp(side // 2, global_size - side // 2)) - side // 2
                y0 = int(px[i, e, 1].clamp(side // 2, global_size - side // 2)) - side // 2
                views[i, e, :, y0 : y0 + side, x0 : x0 + side] = 1.0
        offset = (rand(n, 2) * 2 - 1) * 0.3 * fovea_size / global_size  # stays inside the fovea
        gaze = (centres + offset[:, None, :]).clamp(-1, 1)
        state = torch.randn(n, K.STATE_DIM, generator=g)
        wrench = torch.randn(n, window, len(K.WRENCH_CHANNELS), generator=g)
        scaled_offset = offset * (global_size / fovea_size) / 0.3  # ~U(-1, 1)
        features = {
            "gaze_mdn": None,
            "global_action": torch.cat([scaled_offset, state], 1),
            "local_action": scaled_offset,
            "classifier": None,
            "force_net": torch.cat([scaled_offset, wrench.mean(1) * window**0.5], 1),
            "no_gaze": torch.cat([centre / 0.6, state], 1),
        }
        if target not in features:
            raise ValueError(f"unknown target network {target!r}")
        x = features[target]
        if x is not None:
            a_gen = torch.Generator().manual_seed(map_seed)
            a = torch.randn(x.shape[1], K.ACTION_DIM, generator=a_gen) / x.shape[1] ** 0.5
            action = x @ a
        else:
            action = torch.zeros(n, K.ACTION_DIM)
        self.items = {
            K.GLOBAL_VIEW: views,
            K.FOVEA: foveate(views, gaze, fovea_size),
            K.GAZE: gaze,
            K.STATE: state,
            K.WRENCH: wrench,
            K.ACTION: action,
            K.PHASE: (scaled_offset.norm(dim=1) < 0.6).float(),
        }
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[i] for k, v in self.items.items()}


def main(argv: list[str] | None = None) -> int:
    from trainer import dist
    from trainer.loop import LoopConfig, seed_everything, train
    from trainer.networks import build_network
    from trainer.profiles import get_profile

    parser = argparse.ArgumentParser(prog="python -m trainer.synthetic", description=__doc__.split("\n\n")[0])
    parser.add_argument("--network", default="global_action")
    parser.add_argument("--profile", default="smoke")
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--epochs", type=int, help="default: the profile's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads per process")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    profile = get_profile(args.profile)
    env = dist.init()
    try:
        sizes = dict(
            global_size=profile.global_size, fovea_size=profile.fovea_size, window=profile.wrench_rows
        )
        n_val = max(1, args.samples // 10)
        data = SyntheticSteps(args.samples, target=args.network, seed=args.seed, **sizes)
        val = SyntheticSteps(n_val, target=args.network, seed=args.seed + 1, **sizes)
        seed_everything(args.seed)
        model = build_network(args.network, profile.network_config(args.network, with_wrench=True))
        cfg = LoopConfig(
            epochs=args.epochs if args.epochs is not None else profile.epochs,
            lr=profile.lr,
            weight_decay=profile.weight_decay,
            batch_size=profile.batch_size,
            seed=args.seed,
            progress=False,
            name=args.network,
        )
        result = train(model, data, val, cfg, checkpoint_dir=args.out / "checkpoint")
        checksum = torch.tensor(
            [sum(p.detach().double().sum() for p in model.parameters()).item()], device=env.device
        )
        spread = _max_minus_min(checksum)
        if env.is_main:
            args.out.mkdir(parents=True, exist_ok=True)
            summary = {
                "network": args.network,
                "profile": profile.name,
                "world_size": env.world_size,
                "device": str(env.device),
                "ranks_in_sync": spread == 0.0,
                "history": result.history,
                "best_epoch": result.best_epoch,
            }
            (args.out / "result.json").write_text(json.dumps(summary, indent=1))
        # every rank here before any leaves the group: a rank tearing its gloo pairs down while rank 0
        # still writes made rank 0 abort at exit under load (as train_cli does)
        dist.barrier()
    finally:
        dist.shutdown()
    return 0


def _max_minus_min(x: torch.Tensor) -> float:
    import torch.distributed as tdist

    if not tdist.is_initialized():
        return 0.0
    hi, lo = x.clone(), x.clone()
    tdist.all_reduce(hi, op=tdist.ReduceOp.MAX)
    tdist.all_reduce(lo, op=tdist.ReduceOp.MIN)
    return float((hi - lo).abs().max())


if __name__ == "__main__":
    from trainer.dist import exit_process

    exit_process(main())
