"""7. Image path: the master's JPEG encode and the dataset's decode against simplejpeg called directly.

Frames: stereo 256² global views rendered from the master variant of the sim (services/sim/render.py).
    encode  services.master.encode.stereo_frame (both eyes, q90, into the StereoFrame message) vs
            simplejpeg.encode_jpeg on the same two arrays (q90, RGB)
    decode  trainer.dataset.episode.decode_view(jpeg, size) (the shard → cache path; the robot runtime's
            view_tensor uses it too) vs simplejpeg.decode_jpeg with the same arguments, at the `cpu`
            profile's view size (DCT-scaled decode) and the `paper` profile's 256²; where no resize is left
            decode_view returns the decoder's (H, W, 3) buffer as a (3, H, W) view, so the CHW transpose
            happens in the copy its consumers make anyway (read_episode's frames array, view_tensor's stack)
Rates are per CPU-second of the measuring thread (time.thread_time), in 12 alternating slices per side:
single-threaded codec work measured this way does not count the neighbours' load, but the machine's own
speed drifts (a full run once had a whole side's median 33 % below the other's while the slices' ranges
overlapped), so the ratio is the median of the slice pairs' ratios, each pair run back to back.
"""

from __future__ import annotations

import time

from bench.common import Report, Table, bench_args, finish, paired_row


def _rate(fn, items, seconds: float) -> float:
    """Items per CPU-second of this thread (time.thread_time: the neighbours' load does not count)."""
    n, t0 = 0, time.thread_time()
    while time.thread_time() - t0 < seconds:
        for it in items:
            fn(it)
        n += len(items)
    return n / (time.thread_time() - t0)


def _paired(m2r_fn, m2r_items, base_fn, base_items, seconds: float, slices: int = 12):
    """Alternating short slices of both sides; returns (m2r rates, baseline rates), one per slice."""
    m, b = [], []
    for _ in range(slices):
        b.append(_rate(base_fn, base_items, seconds / slices))
        m.append(_rate(m2r_fn, m2r_items, seconds / slices))
    return m, b


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("image", "Image path: JPEG encode and decode")
    report.how = (
        "The master's encode (services/master/encode.py stereo_frame) and the dataset's decode "
        "(trainer.dataset.episode.decode_view) against simplejpeg called directly on the same rendered "
        "256² stereo frames, alternated in short slices, per CPU-second of the measuring thread."
    )
    import numpy as np
    import simplejpeg

    import services.sim  # noqa: F401
    from services.master.encode import JPEG_QUALITY, stereo_frame
    from services.master.rig import StereoCapture
    from services.master.rigs.sim import camera_views
    from services.sim.demonstrator import home_tip_poses
    from services.sim.render import StereoRenderer
    from services.sim.rig import home_joint_angles
    from services.sim.scene import SceneConfig
    from services.sim.world import EpisodeSetup, SimWorld
    from trainer.dataset.episode import decode_view
    from trainer.profiles import get_profile

    cpu = get_profile("cpu").view_size  # what the cpu profile decodes its views to
    world = SimWorld(SceneConfig(variant="master"))
    world.reset(EpisodeSetup((0.47, -0.01), 0.2, 0.2), home_joint_angles(world, home_tip_poses()), 0.085)
    renderer = StereoRenderer(world.model)
    frames = []
    for _ in range(12):
        world.step(25)
        frames.append(renderer.render(world.data))
    renderer.close()
    views = camera_views()
    captures = [StereoCapture(left, right, views["left"], views["right"]) for left, right in frames]
    jpegs = [
        simplejpeg.encode_jpeg(np.ascontiguousarray(f), quality=JPEG_QUALITY, colorspace="RGB")
        for pair in frames
        for f in pair
    ]

    def direct_encode(pair) -> None:
        for rgb in pair:
            simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality=JPEG_QUALITY, colorspace="RGB")

    cases = [
        (
            "encode, stereo frames/s",
            lambda c: stereo_frame(c),
            captures,
            direct_encode,
            frames,
            "simplejpeg.encode_jpeg",
        ),
        (
            f"decode to {cpu}² (cpu profile), images/s",
            lambda j: decode_view(j, cpu),
            jpegs,
            lambda j: simplejpeg.decode_jpeg(j, colorspace="RGB", min_height=cpu, min_width=cpu),
            jpegs,
            "simplejpeg.decode_jpeg (scaled)",
        ),
        (
            "decode to 256² (paper profile), images/s",
            lambda j: decode_view(j, 256),
            jpegs,
            lambda j: simplejpeg.decode_jpeg(j, colorspace="RGB"),
            jpegs,
            "simplejpeg.decode_jpeg",
        ),
    ]
    secs = 0.6 if args.quick else 3.0  # CPU seconds per side, in 12 alternating slices
    rows = []
    for name, m2r_fn, m2r_items, base_fn, base_items, base_label in cases:
        m_r, b_r = _paired(m2r_fn, m2r_items, base_fn, base_items, secs)
        row = paired_row(name, m_r, b_r, "per CPU-s", base_label, 0.90)
        report.add(row)
        rows.append([name, row.value, min(m_r), max(m_r), row.baseline, min(b_r), max(b_r)])
    decoded = [simplejpeg.decode_jpeg(j, colorspace="RGB") for j in jpegs]
    chw = _rate(lambda rgb: np.ascontiguousarray(rgb.transpose(2, 0, 1)), decoded, secs)
    dec = _rate(lambda j: simplejpeg.decode_jpeg(j, colorspace="RGB"), jpegs, secs)
    report.note(
        f"A C-order CHW copy of a decoded 256² image (np.ascontiguousarray(rgb.transpose(2, 0, 1))) costs "
        f"{1e6 / chw:.0f} µs against the decode's {1e6 / dec:.0f} µs ({100 * dec / chw:.0f} %); decode_view "
        "leaves it to the copy its consumers make into their own arrays (it returns a (3, H, W) view of the "
        "decoded buffer when no resize is needed)."
    )
    sizes = [len(j) for j in jpegs]
    report.tables.append(
        Table(
            f"Runs ({len(frames)} rendered stereo frames, JPEG q{JPEG_QUALITY}, "
            f"{np.mean(sizes) / 1e3:.1f} kB/eye)",
            [
                "case",
                "m2r median",
                "m2r min",
                "m2r max",
                "simplejpeg median",
                "simplejpeg min",
                "simplejpeg max",
            ],
            rows,
        )
    )
    finish(report, args)


if __name__ == "__main__":
    main()
