"""Candidates chosen in the twin: train a subtask's networks K times from K seeds and keep the set that
does best in closed loop (ours, not the paper's; `m2r train --candidates K`).

Why: runs of one recipe on one recording spread more than recipes differ, and open loop cannot tell
them apart (docs/evaluation.md, "Which run, not which recipe"): GraspCap alone from the demonstration's
hand-over, the wide-open recording, 50 trials, gave 4/50 and 26/50 on one split at training seeds 0
and 1, and 11/50 and 50/50 on another, while their validation losses were alike. What separates them
happens in the closed loop, where each step starts from the last one's error, so the twin is the place
to choose.

How: the candidates are trained as an ensemble's members (trainer.pipeline: member m at seed + 1000·m,
on the same split and normalisation). Each candidate's networks are written as a version into a scratch
registry under the run's directory, loaded as the robot loads a version, and run in the twin
(services.robot.evaluate, the robot's default transition rule and limits) from `trials` starts that are
never validation episodes, so those stay untouched for `m2r eval`: training episodes (the default); or
the episodes of a selection split (`m2r train --select-split F`: that share held out of training and
validation, trainer.dataset.build); or fresh seeded draws from the bottle region (`--select-starts
region`: nothing held out, only from the task's start). The last two are bottle poses no candidate was
fitted to. The subtasks are chosen in the task's order, and a candidate runs from the episode's start
behind the sets already kept for the subtasks before it (`chain`, the default), so it is judged from the
hand-overs the robot's own earlier networks leave it; where those were not trained in this run (`m2r
train --subtask GraspCap`), or with `chain` off, it runs from the demonstration's hand-over. Per subtask
the candidate with the most successes (cumulative, up to its subtask; a GraspBottle success counts with
the right hand on the bottle's axis, GRASP_AXIS_LIMIT_M) is kept (the lowest seed on a tie)
and written as the version's one set of that subtask; the metrics record every candidate's count
("<subtask>.select/successes_<m>").

Why the chain: the GraspCap candidate that grasped the cap in 20 of 20 training starts from the
demonstration's hand-over, and in 44 of 50 validation starts, grasped it in 18 of 47 after the same
version's own GraspBottle (it closed 5-15 mm above the cap's middle there, 0-3 mm after the
demonstration's; docs/evaluation.md).

With `keep_best` N > 1 the N candidates with the most successes are also run together, as an ensemble
(the robot acts on the mean of their chains' actions, trainer.policy), from the same starts; the
ensemble is kept when it succeeds more often than the best candidate alone (its members in the order of
their counts, the best first), the best one alone otherwise ("<subtask>.select/ensemble_successes",
"<subtask>.select/members": how many were kept, "<subtask>.select/member_<j>": which). The ensemble's
one count is compared with the best of N counts, which noise lifts, so "strictly more" leans to the
single set (also the cheaper one: one chain a step). Fine-tuning such a version trains its first
member only (trainer.jobs.load_parent says so in the log).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from services.common.errors import ConfigError
from services.common.task import SUBTASKS
from trainer.pipeline import TrainedPolicy, publish_policy
from trainer.profiles import Profile

log = logging.getLogger("m2r.trainer.twin_select")

SCRATCH_POLICY = "candidates"
# A GraspBottle candidate's trial counts only with the right tip this close to the bottle's axis: every
# demonstration grasps on it (1 mm), GraspCap's gaze MDN looks just above the right hand, and after the
# robot's own GraspBottle the cap was grasped in 30 of 36 trials with the hand within 17 mm of the axis,
# 2 of 14 beyond (docs/evaluation.md, "Where GraspCap's gaze looks").
GRASP_AXIS_LIMIT_M = 0.015
# The seeds of the region draws candidates are chosen on (`--select-starts region`): above those of `m2r
# eval --starts region` (services.robot.starts.EVAL_SEED_BASE, 2⁴⁰) and of the recorded episodes
REGION_SEED_BASE = 1 << 41
SELECT_ORDER_KEY = 17  # the second word of the seed of the order training episodes are taken in

# (a policy holding one candidate set for `subtask`, or an ensemble of several, the subtask) → successes
Scorer = Callable[[TrainedPolicy, str], int]


def candidate_profile(profile: Profile, subtasks, candidates: int) -> Profile:
    """The profile that trains `candidates` members of each of `subtasks`' networks."""
    if candidates < 1:
        raise ConfigError(f"--candidates must be at least 1, got {candidates}")
    if profile.ensemble and candidates > 1:
        raise ConfigError(f"profile {profile.name!r} trains an ensemble; candidates would replace it")
    return replace(profile, ensemble=tuple((s, candidates) for s in subtasks)) if candidates > 1 else profile


def candidate(
    trained: TrainedPolicy, subtask: str, members: int | list[int], profile: Profile
) -> TrainedPolicy:
    """`subtask`'s networks of one member, named as a single set's, with their metrics; of several
    members (a list), named as an ensemble's in that order under `profile` with that ensemble."""
    members = [members] if isinstance(members, int) else list(members)
    spec = next(s for s in trained.specs if s.subtask == subtask)
    names = {
        spec.network_name(role, m): spec.network_name(role, j)
        for j, m in enumerate(members)
        for role in spec.roles
    }
    networks = {new: trained.networks[old] for old, new in names.items()}
    results = {new: trained.results[old] for old, new in names.items()}
    metrics = {}
    for key, value in trained.metrics.items():
        net, _, metric = key.partition("/")
        if net in names:
            metrics[f"{names[net]}/{metric}"] = value
    if len(members) > 1:
        profile = replace(profile, ensemble=((subtask, len(members)),))
    return TrainedPolicy(profile, [spec], networks, results, metrics)


def behind(kept: list[TrainedPolicy], one: TrainedPolicy) -> TrainedPolicy:
    """`one` (a subtask's candidate) behind the sets `kept` for the subtasks before it, as one policy."""
    if not kept:
        return one
    parts = [*kept, one]
    ensembles = tuple(e for p in parts for e in p.profile.ensemble)
    return TrainedPolicy(
        replace(one.profile, ensemble=ensembles),
        [spec for p in parts for spec in p.specs],
        {k: v for p in parts for k, v in p.networks.items()},
        {k: v for p in parts for k, v in p.results.items()},
        {k: v for p in parts for k, v in p.metrics.items()},
    )


def select_candidates(
    trained: TrainedPolicy,
    profile: Profile,
    candidates: int,
    score: Scorer,
    subtasks=None,
    keep_best: int = 1,
    *,
    chain: bool = True,
) -> TrainedPolicy:
    """One set of networks per subtask: for `subtasks` (None: all) the candidate `score` rates highest
    (the lowest member on a tie), or the ensemble of the `keep_best` best when it rates higher still; for
    the others their only set. With `chain` a candidate is scored behind the sets kept for the subtasks
    before it (in the order of `trained.specs`, the task's). `profile` is the profile without the
    candidates' ensemble (the version records it with the ensembles kept here)."""
    if candidates == 1:
        return trained
    if not 1 <= keep_best <= candidates:
        raise ConfigError(f"--keep-best must be between 1 and --candidates ({candidates}), got {keep_best}")
    networks, results, metrics, ensembles = {}, {}, {}, []
    earlier: list[TrainedPolicy] = []  # the sets kept so far, each its subtask's alone
    for spec in trained.specs:
        s = spec.subtask
        members = [0]  # a subtask not chosen here has one set, member 0
        if subtasks is None or s in subtasks:
            # behind the kept sets only when they and this subtask run on from the task's first subtask
            held = [p.specs[0].subtask for p in earlier] + [s]
            before = earlier if chain and tuple(held) == SUBTASKS[: len(held)] else []
            counts = [
                int(score(behind(before, candidate(trained, s, m, profile)), s)) for m in range(candidates)
            ]
            metrics |= {f"{s}.select/successes_{m}": float(c) for m, c in enumerate(counts)}
            ranked = sorted(range(candidates), key=lambda m: (-counts[m], m))
            members = ranked[:1]
            if keep_best > 1:
                together = int(score(behind(before, candidate(trained, s, ranked[:keep_best], profile)), s))
                metrics[f"{s}.select/ensemble_successes"] = float(together)
                if together > counts[ranked[0]]:
                    members = ranked[:keep_best]
                    ensembles.append((s, keep_best))
                log.info("%s: the best %d together succeeded %d times", s, keep_best, together)
            metrics[f"{s}.select/kept"] = float(members[0])
            metrics[f"{s}.select/members"] = float(len(members))
            metrics |= {f"{s}.select/member_{j}": float(m) for j, m in enumerate(members)}
            log.info("%s: candidates' successes %s, kept %s", s, counts, members)
        kept = candidate(trained, s, members, profile)
        earlier.append(kept)
        networks |= kept.networks
        results |= kept.results
        metrics |= kept.metrics
    kept_profile = replace(profile, ensemble=tuple(ensembles)) if ensembles else profile
    return TrainedPolicy(kept_profile, trained.specs, networks, results, metrics)


class TwinScorer:
    """Scores a candidate by running it in the twin from `trials` starts up to the end of `subtask`: with
    `starts` "episodes" the selection split's episodes (the training episodes' when it has none; a seeded
    pick, every episode once before any twice), with "region" fresh seeded draws from the bottle region
    (REGION_SEED_BASE: none of them an evaluation's or an episode's); from the demonstration's hand-over
    to the first subtask the policy holds (the start when it holds every subtask up to `subtask`)."""

    def __init__(
        self,
        corpus,
        scratch: Path,
        *,
        trials: int,
        seed: int,
        starts: str = "episodes",
        progress: bool = True,
    ) -> None:
        if trials < 1:
            raise ConfigError(f"--select-trials must be at least 1, got {trials}")
        self.source = "region" if starts == "region" else "selection" if corpus.select_uids else "training"
        uids = corpus.train_uids if starts == "region" else corpus.select_uids or corpus.train_uids
        records = [corpus.episodes[u] for u in uids if corpus.episodes[u].seed is not None]
        if not records:
            raise ConfigError(
                f"choosing candidates in the twin needs {self.source} episodes with simulator seeds"
            )
        self.bottle = Counter(r.bottle.upper() for r in records).most_common(1)[0][0]
        records = [r for r in records if r.bottle.upper() == self.bottle]
        from services.robot.starts import TrialStart, cycled, region_starts

        if self.source == "region":
            self.starts = region_starts(trials, seed, REGION_SEED_BASE)
        else:
            episodes = [TrialStart(int(r.seed), self.source, r.episode_uid) for r in records]
            self.starts = cycled(episodes, trials, seed, SELECT_ORDER_KEY)
        self.corpus, self.scratch, self.seed, self.progress = corpus, Path(scratch), seed, progress

    def __call__(self, one: TrainedPolicy, subtask: str) -> int:
        from tqdm import tqdm

        from services.robot import evaluate as E
        from services.robot.runtime import LoadedPolicy
        from services.robot.settings import RobotSettings
        from trainer.registry import signing, store

        path = publish_policy(
            one,
            self.scratch,
            SCRATCH_POLICY,
            normalization=self.corpus.normalization.to_dict(),
            provenance=self.corpus.provenance(),
        )
        mv = store.load_version(path, signing.trusted_keys(self.scratch / "keys"))
        held = tuple(spec.subtask for spec in one.specs)
        loaded = LoadedPolicy.from_model_version(mv, subtasks=held)
        settings = RobotSettings()
        config = E.EvalConfig(
            bottle=self.bottle,
            seed=self.seed,
            rule=settings.transitions.rule(),
            control_hz=settings.control_hz,
            limits=settings.safety.limits(),
            until=subtask,
            handoff=held[0],
        )
        with tqdm(
            total=len(self.starts), desc=f"{subtask} {mv.version} in the twin", disable=not self.progress
        ) as bar:
            evaluation = E.evaluate(loaded, config, self.starts, progress=lambda _t: bar.update())
        return sum(counts_for_choice(t, subtask) for t in evaluation.trials)


def counts_for_choice(trial, subtask: str) -> bool:
    """Whether a scorer's trial (services.robot.evaluate.TrialResult) counts for its candidate: handed
    over, succeeded up to `subtask`, and for GraspBottle with the right hand within GRASP_AXIS_LIMIT_M of
    the bottle's axis (a grasp GraspCap can follow)."""
    if not (trial.handed_over and trial.cumulative.get(subtask, False)):
        return False
    if subtask != "GraspBottle":
        return True
    off = trial.grasp_off_axis_mm
    return off is not None and off <= 1e3 * GRASP_AXIS_LIMIT_M
