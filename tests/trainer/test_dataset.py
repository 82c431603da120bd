"""Datasets from shards: alignment at the control rate, the batch contract, the split, the decode cache,
provenance, and which episodes are used."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from services.ingest.catalog import Catalog
from services.kinematics.state import action7
from tests.trainer.conftest import copy_home, episodes_of
from trainer import batch as K
from trainer.dataset import build as build_mod
from trainer.dataset import episode as episode_mod
from trainer.dataset.build import build_corpus, hold_out, split_episodes
from trainer.dataset.episode import DatasetError, EpisodeStreams, cache_path, load_cache
from trainer.dataset.steps import episode_steps
from trainer.dataset.torch_data import StepDataset, fit_normalization
from trainer.networks.foveation import foveate, global_from_view
from trainer.profiles import get_profile

SMOKE = get_profile("smoke")
MS = 1_000_000


def synthetic_streams(*, gaze_gap_s: tuple[float, float] | None = None) -> EpisodeStreams:
    """2 s of streams: joints 100 Hz with x = t, frames 10 Hz (+2 ms) whose pixels hold their index,
    gaze 120 Hz, wrench 500 Hz with every channel = sample index; GraspBottle from 0.25 s, GraspCap 1 s."""
    j_t = np.arange(0, 2000, 10, dtype=np.int64) * MS
    state = np.zeros((len(j_t), 2, 7))
    state[:, :, 0] = j_t[:, None] / 1e9
    f_t = (np.arange(20, dtype=np.int64) * 100 + 2) * MS
    frames = np.broadcast_to(
        np.arange(20, dtype=np.uint8)[:, None, None, None, None], (20, 2, 3, 8, 8)
    ).copy()
    g_t = np.round(np.arange(0, 2.0, 1 / 120) * 1e9).astype(np.int64)
    if gaze_gap_s is not None:
        g_t = g_t[(g_t < gaze_gap_s[0] * 1e9) | (g_t >= gaze_gap_s[1] * 1e9)]
    w_t = np.arange(0, 1000, dtype=np.int64) * 2 * MS
    truth = (j_t >= 500 * MS).astype(np.int8)
    return EpisodeStreams(
        episode_uid="synthetic",
        sha256="00" * 32,
        view_size=8,
        frames_t_ns=f_t,
        frames=frames,
        joints_t_ns=j_t,
        state7=state,
        q_rad=np.zeros((len(j_t), 2, 6)),
        local_truth=truth,
        gaze_t_ns=g_t,
        gaze=np.zeros((len(g_t), 2, 2), np.float32),
        wrench_t_ns=w_t,
        wrench=np.repeat(np.arange(1000, dtype=np.float32)[:, None], 12, axis=1),
        boundaries=[("GraspBottle", 250 * MS), ("GraspCap", 1000 * MS)],
        end_t_ns=2000 * MS,
    )


def test_steps_take_the_latest_sample_of_every_stream_at_each_control_instant() -> None:
    table = episode_steps(synthetic_streams(), "GraspBottle", rate_hz=10.0, window=4)
    # t_k = 0.25 + 0.1 k while t_k + 0.1 <= 1.0 (the next instant must be inside the span)
    assert table.t_ns.tolist() == [(250 + 100 * k) * MS for k in range(7)]
    assert np.allclose(table.state7[:, 0], table.t_ns / 1e9)  # the joint sample at exactly t_k
    assert np.allclose(table.action7[:, 0], 0.1) and np.allclose(table.action7[:, 1:], 0.0)
    frame_numbers = table.frames[table.frame_index][:, 0, 0, 0, 0]
    assert frame_numbers.tolist() == [2, 3, 4, 5, 6, 7, 8]  # frame j is captured at 0.1 j + 0.002 s
    assert table.wrench.shape == (7, 4, 12)
    assert table.wrench[0, :, 0].tolist() == [122, 123, 124, 125]  # sample i at 2 i ms: the last 4 ≤ 0.25 s
    assert table.truth.tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert table.dropped == 0 and table.step.tolist() == list(range(7))


def test_the_f_t_window_is_padded_at_the_episode_start_and_stale_streams_drop_steps() -> None:
    ep = dataclasses.replace(
        synthetic_streams(), boundaries=[("GraspBottle", 2 * MS), ("GraspCap", 1000 * MS)]
    )
    table = episode_steps(ep, "GraspBottle", rate_hz=10.0, window=4)
    assert table.wrench[0, :, 0].tolist() == [0, 0, 0, 1]  # 2 ms: samples 0 and 1 exist, padded with 0
    gap = episode_steps(
        synthetic_streams(gaze_gap_s=(0.5, 0.9)), "GraspBottle", rate_hz=10, window=4, max_age_s=0.2
    )
    # no gaze between 0.5 and 0.9 s: at 0.75 and 0.85 s the latest gaze is older than 0.2 s
    assert [int(t / MS) for t in gap.t_ns] == [250, 350, 450, 550, 650]
    assert gap.dropped == 2
    assert episode_steps(synthetic_streams(), "Rotate", rate_hz=10, window=4) is None  # no such span


def test_the_f_t_history_holds_the_mean_of_each_past_control_period_before_the_raw_window() -> None:
    table = episode_steps(synthetic_streams(), "GraspBottle", rate_hz=10.0, window=4, history=3)
    assert table.wrench.shape == (7, 7, 12)
    # step 0 at 250 ms; periods (-50, 50], (50, 150], (150, 250] ms hold samples 0-25, 26-75, 76-125
    assert table.wrench[0, :, 0].tolist() == [12.5, 50.5, 100.5, 122, 123, 124, 125]
    assert table.wrench[1, :3, 0].tolist() == [50.5, 100.5, 150.5]  # one period later, shifted by one


def test_the_runtime_builds_the_f_t_rows_the_training_data_has() -> None:
    """services.robot.runtime.WrenchInput from 64-row observation rings every 100 ms, against the steps'
    history + window, once the runtime has seen a whole history of periods."""
    from services.robot.runtime import WrenchInput

    ep = synthetic_streams()
    ep.wrench = np.random.default_rng(1).normal(size=ep.wrench.shape).astype(np.float32)
    table = episode_steps(ep, "GraspCap", rate_hz=10.0, window=4, history=3)
    rows = WrenchInput(window=4, history=3, period_rows=50)
    seen = {}
    for t_ms in range(300, 2000, 100):  # the runtime's steps, 7 periods before GraspCap's first
        newest = int(np.searchsorted(ep.wrench_t_ns, t_ms * MS, side="right"))
        seen[t_ms] = rows(ep.wrench[max(0, newest - 64) : newest])
    for k, t in enumerate(table.t_ns):
        assert np.allclose(table.wrench[k], seen[int(t // MS)], atol=1e-5), k


def test_foveae_are_cut_from_the_sharp_view_and_global_views_are_its_block_means() -> None:
    ep = synthetic_streams()
    ep.frames = np.random.default_rng(0).integers(0, 256, ep.frames.shape, dtype=np.uint8)  # 8² views
    ep.gaze[:] = [0.3, -0.2]
    table = episode_steps(ep, "GraspBottle", rate_hz=10.0, window=4)
    ds = StepDataset(table, fit_normalization({"GraspBottle": table}), 4, global_size=4)
    batch = K.to_model(ds.__getitems__([1, 3]), "cpu")
    view = torch.from_numpy(table.frames[table.frame_index[[1, 3]]]).float()  # (2, E, 3, 8, 8)
    assert batch[K.GLOBAL_VIEW].shape == (2, 2, 3, 4, 4) and batch[K.FOVEA].shape == (2, 2, 3, 4, 4)
    assert torch.allclose(batch[K.GLOBAL_VIEW], global_from_view(view, 4).round() / 255, atol=1e-6)
    assert torch.equal(batch[K.FOVEA], foveate(view / 255, batch[K.GAZE], 4))  # at the view's pixels
    assert torch.equal(
        batch[K.FOVEA], K.to_model(ds.renormalized(ds.normalization).__getitems__([1, 3]), "cpu")[K.FOVEA]
    )


def test_recorded_shards_make_batches_in_the_contract(recorded_home: Path, tmp_path: Path) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    corpus = build_corpus(home, SMOKE, ("GraspBottle", "GraspCap", "Rotate"))
    records = {r.episode_uid: r for r in episodes_of(home)}
    assert set(corpus.episodes) == set(records)
    assert set(corpus.train_uids) | set(corpus.val_uids) == set(records)
    assert not set(corpus.train_uids) & set(corpus.val_uids) and corpus.val_uids
    g, f, t = SMOKE.global_size, SMOKE.fovea_size, SMOKE.wrench_rows
    for subtask, ds in corpus.train.items():
        assert len(ds) > 20
        stored = ds[len(ds) // 2]
        assert stored[K.GLOBAL_VIEW].dtype == stored[K.FOVEA].dtype == torch.uint8  # images as stored
        item = K.to_model(stored, "cpu")  # what a network gets
        shapes = {k: tuple(v.shape) for k, v in item.items()}
        assert shapes == {
            K.GLOBAL_VIEW: (2, 3, g, g),
            K.FOVEA: (2, 3, f, f),
            K.GAZE: (2, 2),
            K.STATE: (K.STATE_DIM,),
            K.WRENCH: (t, len(K.WRENCH_CHANNELS)),
            K.ACTION: (K.ACTION_DIM,),
            K.PHASE: (),
        }
        assert all(v.dtype == torch.float32 for v in item.values())
        assert item[K.GLOBAL_VIEW].min() >= 0.0 and item[K.GLOBAL_VIEW].max() <= 1.0
        assert item[K.GLOBAL_VIEW].std() > 0.01  # a real picture, not a blank
        assert torch.equal(item[K.FOVEA], foveate(item[K.GLOBAL_VIEW][None], item[K.GAZE][None], f)[0])
        assert item[K.GAZE].abs().max() <= 1.0
        # normalised on the training split: mean ~0, std ~1 per action dimension that moves
        a = ds.action
        assert a.mean(0).abs().max() < 1e-3
        table = ds.table
        ns = np.diff(table.t_ns)[np.diff(table.episode) == 0]
        assert (ns % (100 * MS) == 0).all() and (ns > 0).all(), f"{subtask}: steps are not on the 10 Hz grid"
        # the waits are left out (trainer.dataset.augment.IdleSteps): every kept step moves something
        assert SMOKE.idle.moving(table.action7).all() and (ns > 100 * MS).any()
        next_step = (np.diff(table.episode) == 0) & (np.diff(table.t_ns) == 100 * MS)
        assert np.allclose(
            action7(table.state7[:-1], table.state7[1:])[next_step], table.action7[:-1][next_step]
        )
        sources = set(corpus.label_sources[subtask].values())
        assert sources == {"truth"}  # sim episodes carry ground-truth labels
    phase = corpus.train["GraspCap"].phase
    assert 0 < phase.mean() < 1  # both global and local steps
    prov = corpus.provenance(parent_version="v0001")
    assert {(s.episode_uid, s.sha256) for s in prov.shards} == {(u, r.sha256) for u, r in records.items()}
    assert prov.parent_version == "v0001" and prov.profile == "smoke"
    assert set(corpus.normalization.stats) == {
        f"{s}/{k}" for s in corpus.train for k in ("state", "action", "wrench")
    }


def test_epochs_read_the_decode_cache_not_the_jpegs(
    recorded_home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    for r in episodes_of(home):  # caches of the naming before (by profile name) and other view sizes
        cache_path(home, r.sha256, 48).parent.mkdir(parents=True, exist_ok=True)
        for name in ("smoke", "cpu", "48px", "cpu.partial"):
            (home / "cache" / f"{r.sha256}-{name}.safetensors").write_bytes(b"old")
    first = build_corpus(home, SMOKE, ("GraspBottle",))
    for r in episodes_of(home):
        assert cache_path(home, r.sha256, SMOKE.view_size).is_file()
        assert sorted(p.name for p in (home / "cache").glob(f"{r.sha256}-*")) == sorted(
            f"{r.sha256}-{n}.safetensors" for n in (f"{SMOKE.view_size}px", "48px", "cpu.partial")
        )  # the old names removed; another size's file and a name of neither form kept

    def no_decoding(*_args, **_kwargs):
        raise AssertionError("decoded a shard although its cache is there")

    monkeypatch.setattr(episode_mod, "read_episode", no_decoding)
    second = build_corpus(home, SMOKE, ("GraspBottle",))
    assert torch.equal(first.train["GraspBottle"].frames, second.train["GraspBottle"].frames)
    assert torch.equal(first.train["GraspBottle"].action, second.train["GraspBottle"].action)
    record = episodes_of(home)[0]
    path = cache_path(home, record.sha256, SMOKE.view_size)
    assert load_cache(path, record.sha256, SMOKE.view_size) is not None
    assert load_cache(path, record.sha256, 64) is None  # another image size: rebuilt, not misread
    assert load_cache(path, "ff" * 32, SMOKE.view_size) is None


def test_a_subtask_with_its_own_view_size_gets_sharper_foveae_from_its_own_cache(
    recorded_home: Path, tmp_path: Path
) -> None:
    """Profile.subtask_views: GraspCap's foveae are cut from a 64² view while GraspBottle keeps the
    profile's 32²; both see the same 32² global view, each size decoded once into its own cache file."""
    home = copy_home(recorded_home, tmp_path / "home")
    profile = get_profile("smoke", subtask_views=(("GraspCap", 64, 32),))
    corpus = build_corpus(home, profile, ("GraspBottle", "GraspCap"))
    for subtask, (view, fovea) in {"GraspBottle": (32, 16), "GraspCap": (64, 32)}.items():
        ds = corpus.train[subtask]
        assert tuple(ds.views.shape[-2:]) == (view, view)
        item = K.to_model(ds[len(ds) // 2], "cpu")
        assert tuple(item[K.FOVEA].shape) == (2, 3, fovea, fovea)
        assert tuple(item[K.GLOBAL_VIEW].shape) == (2, 3, 32, 32)
    for r in episodes_of(home):
        assert cache_path(home, r.sha256, 32).is_file() and cache_path(home, r.sha256, 64).is_file()
    # the global view of a sharp frame is the plain frame's: the block means of a 64² decode against a 32²
    # decode of the same JPEG, a few levels apart at most
    plain = build_corpus(home, SMOKE, ("GraspCap",)).train["GraspCap"]
    sharp = corpus.train["GraspCap"]
    assert len(plain) == len(sharp)
    levels = (plain.frames.float() - sharp.frames.float()).abs()
    assert levels.mean() < 0.5 and levels.max() <= 4, (levels.mean(), levels.max())


def test_aborted_episodes_are_left_out_and_a_changed_shard_is_refused_and_named(
    recorded_home: Path, tmp_path: Path
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    records = episodes_of(home)
    record = records[0]
    with Catalog.open(home) as catalog:
        catalog.insert(dataclasses.replace(record, episode_uid="ab" * 16, status="aborted", streams={}))
    assert "ab" * 16 not in {r.episode_uid for r in build_mod.catalog_episodes(home)}

    def damage(r) -> None:
        shard = home / r.path
        data = bytearray(shard.read_bytes())
        data[len(data) // 2] ^= 0xFF
        shard.write_bytes(bytes(data))

    damage(record)
    # one damaged shard is left out and named; the others still train (a retraining does not fail on it)
    corpus = build_corpus(home, SMOKE, ("GraspBottle",), use_cache=False)
    assert record.episode_uid not in corpus.episodes and len(corpus.episodes) == len(records) - 1
    assert list(corpus.unreadable) == [record.episode_uid]
    assert "is not the catalog's" in corpus.unreadable[record.episode_uid]
    assert corpus.summary()["unreadable_episodes"] == 1
    assert any(n.startswith(f"{record.episode_uid}: left out, unreadable: ") for n in corpus.notes)
    for r in records[1:]:
        damage(r)
    with pytest.raises(
        DatasetError, match=r"none of the \d+ committed episodes is readable.*sha256 \w+ is not"
    ):
        build_corpus(home, SMOKE, ("GraspBottle",), use_cache=False)


def test_a_record_that_does_not_decode_leaves_its_episode_out_not_the_run(
    recorded_home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ingest checks a data message's header only, so a shard whose hash is right can still hold a
    record whose body does not parse: its episode is left out and named like an unreadable shard."""
    from services.ingest import shard_reader

    home = copy_home(recorded_home, tmp_path / "home")
    records = episodes_of(home)
    bad = records[0]
    real = shard_reader.read_shard

    def read_with_a_damaged_joints_record(path: Path):
        contents = real(path)
        if path == home / bad.path:
            seq, _ = contents.messages["joints"][3]
            contents.messages["joints"][3] = (seq, b"\xff" * 40)  # not a protobuf message
        return contents

    monkeypatch.setattr(shard_reader, "read_shard", read_with_a_damaged_joints_record)
    corpus = build_corpus(home, SMOKE, ("GraspBottle",), use_cache=False)
    assert list(corpus.unreadable) == [bad.episode_uid]
    assert "a joints record does not decode" in corpus.unreadable[bad.episode_uid]
    assert len(corpus.episodes) == len(records) - 1


def test_the_split_is_by_episode_seeded_and_stable_as_episodes_arrive() -> None:
    uids = [f"{i:032x}" for i in range(200)]
    train, val = split_episodes(uids, 0.1, seed=0)
    assert not set(train) & set(val) and len(train) + len(val) == 200
    assert 20 <= len(val) <= 32  # 10 %, more when the stable core holds more
    assert split_episodes(uids, 0.1, seed=0) == (train, val)
    assert split_episodes(uids, 0.1, seed=1)[1] != val
    core = {u for u in uids if build_mod._unit_hash(0, u) < 0.1}
    _, more_val = split_episodes([*uids, *(f"{i:032x}" for i in range(200, 260))], 0.1, seed=0)
    assert core <= set(more_val) and len(more_val) >= 26  # the core never changes sides
    for n in (2, 4, 16, 20):
        small_train, small_val = split_episodes(uids[:n], 0.1, seed=0)
        assert len(small_val) == max(1, round(0.1 * n)) and len(small_train) == n - len(small_val)


def test_the_selection_split_is_held_out_of_training_seeded_and_leaves_validation_alone() -> None:
    uids = [f"{i:032x}" for i in range(200)]
    train, _ = split_episodes(uids, 0.1, seed=0)
    kept, held = hold_out(train, 0.1, len(uids), seed=0)
    assert len(held) == 20 and len(kept) + len(held) == len(train) and not set(held) & set(kept)
    assert kept == [u for u in train if u in set(kept)]  # the given order
    assert hold_out(train, 0.1, len(uids), seed=0) == (kept, held)
    assert hold_out(train, 0.1, len(uids), seed=1)[1] != held
    assert hold_out(train, 0.0, len(uids), seed=0) == (train, [])
    assert hold_out(train[:3], 0.1, 4, seed=0)[1] and len(hold_out(train[:3], 0.1, 4, seed=0)[1]) == 1
    assert hold_out(train[:1], 0.5, 2, seed=0) == (train[:1], [])  # one episode stays in training


def test_held_out_episodes_train_nothing_and_are_named_for_the_choice(
    recorded_home: Path, tmp_path: Path
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    subtasks = ("GraspBottle",)
    whole = build_corpus(home, SMOKE, subtasks)
    corpus = build_corpus(home, SMOKE, subtasks, select_split=0.25)
    (held,) = corpus.select_uids
    assert held in whole.train_uids and held in corpus.episodes  # its seed and shard stay known
    assert corpus.val_uids == whole.val_uids and set(corpus.train_uids) == set(whole.train_uids) - {held}
    assert len(corpus.train["GraspBottle"]) < len(whole.train["GraspBottle"])
    assert len(corpus.val["GraspBottle"]) == len(whole.val["GraspBottle"])
    assert corpus.description(0)["select_episodes"] == [held] and corpus.summary()["select_episodes"] == 1
    with pytest.raises(DatasetError, match="selection split's fraction must be in \\[0, 1\\), got 1"):
        build_corpus(home, SMOKE, subtasks, select_split=1.0)
