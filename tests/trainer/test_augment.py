"""Closed-loop robustness of the training data: waits left out, state noise with corrective targets, the
gaze MDN's augmented views, and the normalisation floor of near-constant state features."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from services.kinematics.state import action7, apply_action7, encode10
from trainer import batch as K
from trainer.dataset.augment import GazeViews, IdleSteps, StateNoise
from trainer.dataset.torch_data import STATE_MIN_STD, AugmentedGazeViews, NoisyStates, fit_normalization
from trainer.networks.foveation import px_from_normalised
from trainer.normalization import Normalization
from trainer.pipeline import SubtaskData, select_steps, train_policy
from trainer.policy_spec import STATE_READERS
from trainer.profiles import get_profile


def test_idle_steps_are_the_ones_that_move_nothing():
    actions = np.zeros((5, 7))
    actions[1, 0] = 0.002  # a move
    actions[2, 5] = 0.05  # a wrist turn (Rotate)
    actions[3, 6] = -0.004  # the gripper closing with the arm still
    actions[4, :3] = 0.0001  # sensor noise during a wait
    assert IdleSteps().moving(actions).tolist() == [False, True, True, True, False]
    assert IdleSteps(enabled=False).moving(actions).all()


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), fraction=st.floats(0.0, 1.0))
def test_a_perturbed_state_is_sent_to_the_same_next_state(seed, fraction):
    rng = np.random.default_rng(seed)
    state = np.concatenate([rng.uniform(-0.5, 0.5, (64, 3)), rng.uniform(-np.pi, np.pi, (64, 3)),
                            rng.uniform(0, 0.085, (64, 1))], axis=1)  # fmt: skip
    step = rng.normal(0, 0.01, (64, 7))
    nxt = apply_action7(state, step)
    noise = StateNoise(fraction=fraction, scale=3.0, gripper_scale=3.0)
    noisy, target = noise.perturb(state, action7(state, nxt), noise.sigma7(step), rng)
    np.testing.assert_allclose(apply_action7(noisy, target), nxt, atol=1e-12)
    moved = np.abs(action7(state, noisy)).max(axis=1) > 1e-12  # wrapping the angles may round
    assert (moved.mean() <= fraction + 0.3) and (moved.mean() >= fraction - 0.3)


def test_noise_is_scaled_by_the_spread_of_each_action_component():
    actions = np.zeros((1000, 7))
    actions[:, 0] = np.random.default_rng(0).normal(0, 0.01, 1000)
    actions[:, 6] = np.random.default_rng(1).normal(0, 0.002, 1000)
    sigma = StateNoise(scale=2.0, gripper_scale=0.0).sigma7(actions)
    assert sigma[0] == pytest.approx(0.02, rel=0.1) and sigma[1] == 0.0 and sigma[6] == 0.0
    assert not StateNoise(fraction=0.0).enabled
    with pytest.raises(ValueError, match="fraction"):
        StateNoise(fraction=1.5)


def test_near_constant_state_features_are_normalised_by_the_floor():
    states = np.zeros((100, 7))
    states[:, 0] = np.linspace(-0.2, 0.2, 100)  # x moves
    states[:, 3] = np.pi / 2 + np.linspace(-1e-4, 1e-4, 100)  # roll held still
    stats = fit_normalization_of(states)
    std = np.array(stats.std)
    assert std[0] == pytest.approx(states[:, 0].std())  # a real spread is kept
    assert (std >= STATE_MIN_STD).all()
    # 0.01 rad of roll the demonstrations never showed is a small input, not thousands of deviations
    off = states[:1].copy()
    off[0, 3] += 0.01
    norm = Normalization({"s": stats})
    z = norm.normalize("s", torch.from_numpy(encode10(off))) - norm.normalize(
        "s", torch.from_numpy(encode10(states[:1]))
    )
    assert z.abs().max() < 0.2


def fit_normalization_of(states7):
    from trainer.dataset.steps import concat

    table = concat([], "GraspBottle", 8, 4)
    n = len(states7)
    table.state7, table.action7 = states7, np.zeros((n, 7))
    table.wrench = np.zeros((n, 4, 12), np.float32)
    table.t_ns = np.arange(n)
    return fit_normalization({"GraspBottle": table}).stats[f"GraspBottle/{K.STATE}"]


def test_only_the_networks_that_read_the_state_train_on_noisy_states(recorded_home, tmp_path, monkeypatch):
    """GraspCap: the global net reads the state; the local net, classifier and gaze net do not and must
    keep the clean targets."""
    from tests.trainer.conftest import copy_home
    from trainer.dataset.build import build_corpus

    smoke = get_profile("smoke", epochs=1)
    corpus = build_corpus(copy_home(recorded_home, tmp_path / "home"), smoke, ("GraspCap",))
    data = corpus.subtask_data()["GraspCap"]
    assert isinstance(data.state_train, NoisyStates)  # the profile's default
    ds = data.train
    noisy = NoisyStates(ds, StateNoise(fraction=1.0, scale=3.0), seed=0)
    item, clean = noisy[0], ds[0]
    assert not torch.equal(item[K.STATE], clean[K.STATE]) and not torch.equal(item[K.ACTION], clean[K.ACTION])
    assert torch.equal(item[K.FOVEA], clean[K.FOVEA])
    assert len(select_steps(noisy, "local")) == len(select_steps(ds, "local"))

    seen: dict[str, object] = {}
    import trainer.pipeline as P

    real_train = P.train

    def spy(net, train_set, val_set, cfg, **kw):
        seen[cfg.name] = train_set.dataset if hasattr(train_set, "dataset") else train_set
        return real_train(net, train_set, val_set, cfg, **kw)

    monkeypatch.setattr(P, "train", spy)
    views = AugmentedGazeViews(ds, GazeViews(), seed=0)
    train_policy(
        {"GraspCap": SubtaskData(ds, None, state_train=noisy, gaze_train=views)}, smoke, progress=False
    )
    for name, source in seen.items():
        role = name.split(".", 1)[1]
        assert (source is noisy) == (role in STATE_READERS), name
        assert (source is views) == (role == "gaze"), name  # only the gaze MDN sees painted views
    assert "GraspCap.global" in seen and "GraspCap.local" in seen and "GraspCap.gaze" in seen
    assert isinstance(data.gaze_train, AugmentedGazeViews)  # the profile's default
    item, clean = views[0], ds[0]
    assert not torch.equal(item[K.GLOBAL_VIEW], clean[K.GLOBAL_VIEW])
    assert torch.equal(item[K.FOVEA], clean[K.FOVEA]) and torch.equal(item[K.ACTION], clean[K.ACTION])


def test_a_batch_fetched_at_once_equals_the_collated_items(recorded_home, tmp_path):
    from torch.utils.data import Subset, default_collate

    from tests.trainer.conftest import copy_home
    from trainer.dataset.build import build_corpus

    corpus = build_corpus(copy_home(recorded_home, tmp_path / "home"), get_profile("smoke"), ("GraspCap",))
    ds = corpus.train["GraspCap"]
    rows = [5, 0, 17, 3, 3]
    batched, items = ds.__getitems__(rows), default_collate([ds[i] for i in rows])
    assert batched.keys() == items.keys()
    for key in items:
        assert batched[key].dtype == items[key].dtype and torch.equal(batched[key], items[key]), key
    # through a Subset (trainer.pipeline.select_steps) and the state noise, still one batch of the rows
    sub = Subset(NoisyStates(ds, StateNoise(fraction=1.0), seed=3), [1, 2, 4])
    got = sub.__getitems__([0, 2])
    assert got[K.STATE].shape == (2, K.STATE_DIM) and torch.equal(
        got[K.FOVEA], ds.__getitems__([1, 4])[K.FOVEA]
    )


def _marker_views(n: int = 8, size: int = 32):
    """(n, 2, 3, size, size) black views with one white pixel per eye and the gaze on it."""
    rng = np.random.default_rng(0)
    views = torch.zeros(n, 2, 3, size, size)
    px = torch.from_numpy(rng.integers(8, size - 8, (n, 2, 2)))
    px[:, 1, 1] = px[:, 0, 1]  # same row in both eyes, like a rectified stereo pair
    for i in range(n):
        for e in range(2):
            views[i, e, :, px[i, e, 1], px[i, e, 0]] = 1.0
    gaze = 2 * (px.float() + 0.5) / size - 1
    return views, gaze


def test_a_shifted_gaze_view_moves_the_scene_and_its_gaze_target_alike():
    views, gaze = _marker_views()
    plain_shift = GazeViews(rects=0, shift=0.2, gain=0.0, bias=0.0)
    out, moved = plain_shift.apply(views, gaze, torch.Generator().manual_seed(1))
    assert out.shape == views.shape and not torch.equal(moved, gaze)
    for i in range(len(views)):
        for e in range(2):
            yx = (out[i, e, 0] == 1.0).nonzero()
            assert len(yx) == 1, "the marker stays one pixel (no interpolation)"
            target = px_from_normalised(moved[i, e], 32).floor().long()
            assert (yx[0, 1], yx[0, 0]) == (target[0], target[1])
        assert torch.equal(moved[i, 0] - gaze[i, 0], moved[i, 1] - gaze[i, 1])  # one shift for both eyes


def test_gaze_views_paint_rectangles_and_leave_the_rest_alone():
    views = torch.rand(64, 2, 3, 32, 32)
    gaze = torch.zeros(64, 2, 2)
    out, same_gaze = GazeViews(gain=0.0, bias=0.0).apply(views, gaze, torch.Generator().manual_seed(0))
    assert torch.equal(same_gaze, gaze)  # no shift by default
    changed = (out != views).any(dim=2)  # (B, E, H, W)
    assert 0.1 < changed.float().mean() < 0.9
    # outside the rectangles the view is untouched
    assert torch.equal(out[~changed[:, :, None].expand_as(out)], views[~changed[:, :, None].expand_as(out)])
    off, _ = GazeViews(fraction=0.0).apply(views, gaze, torch.Generator().manual_seed(0))
    assert torch.equal(off, views)
    with pytest.raises(ValueError):
        GazeViews(side=(0.5, 0.2))
    assert not GazeViews(rects=0, gain=0.0, bias=0.0).enabled and GazeViews().enabled
    # the subtasks where a robot arm comes next to the gaze target; GraspBottle's MDN trains on plain views
    assert GazeViews().applies_to("GraspCap") and not GazeViews().applies_to("GraspBottle")
