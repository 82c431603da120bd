"""A recorded demonstration: what the twin replays (encoders, grippers, pedal events) and the verdict."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.sim.detectors import TaskOutcome
from services.sim.samples import EpisodeEnd, JointSample, PedalEvent, Sample


@dataclass
class Recording:
    seed: int
    joints: dict[str, list[JointSample]] = field(default_factory=lambda: {"left": [], "right": []})
    events: list[PedalEvent] = field(default_factory=list)
    outcome: TaskOutcome | None = None
    duration_ns: int = 0

    def add(self, sample: Sample) -> None:
        if isinstance(sample, JointSample):
            self.joints[sample.arm].append(sample)
        elif isinstance(sample, PedalEvent):
            self.events.append(sample)
        elif isinstance(sample, EpisodeEnd):
            self.outcome = sample.outcome
            self.duration_ns = sample.stamp_ns


def record(samples, seed: int) -> Recording:
    """Collect a recording from an episode's sample stream (other streams are passed over)."""
    rec = Recording(seed)
    for sample in samples:
        rec.add(sample)
    return rec
