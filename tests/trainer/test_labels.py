"""The real-data labelling workflow on recorded episodes: mark two by hand, train the classifier,
auto-label the rest, review lists an episode that switches local → global twice; train on label files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli.main import main as m2r_main
from tests.trainer.conftest import copy_home, episodes_of
from trainer.dataset.build import build_corpus
from trainer.dataset.episode import DatasetError
from trainer.labels.store import EpisodeLabels, read_labels, transitions, write_labels
from trainer.profiles import get_profile


def m2r_json(capsys, *args: str):
    assert m2r_main(list(args)) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_mark_train_auto_review(recorded_home: Path, tmp_path: Path, capsys) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    data = ["--data", str(home)]
    first, second, *rest = [r.episode_uid for r in episodes_of(home)]
    shown = m2r_json(
        capsys, "label", "show", "--episode", first[:8], "--frames", str(tmp_path / "frames"), "--json", *data
    )
    steps = len(shown["steps"])
    assert steps > 10 and shown["episode_uid"] == first
    assert (tmp_path / "frames" / "0000-left.jpg").read_bytes()[:2] == b"\xff\xd8"  # the recorded JPEGs
    switch = steps // 2
    marked = m2r_json(
        capsys, "label", "mark", "--episode", first[:8], "--switch-step", str(switch), "--json", *data
    )
    assert marked[0]["steps"] == steps
    (tmp_path / "frames.csv").write_text(f"episode_uid,switch_step\n# a comment\n{second},4\n")
    m2r_json(capsys, "label", "mark", "--file", str(tmp_path / "frames.csv"), "--json", *data)
    manual = read_labels(home, first)
    assert manual.source == "manual" and manual.phase == [0] * switch + [1] * (steps - switch)
    assert transitions(read_labels(home, second).phase) == (1, 0)

    info = m2r_json(capsys, "label", "train", "--profile", "smoke", "--threads", "1", "--json", *data)
    assert sorted(info["trained_on"]) == sorted([first, second])
    assert (home / "labels" / "classifier" / "classifier.safetensors").is_file()

    meta_path = home / "labels" / "classifier" / "classifier.json"
    meta = json.loads(meta_path.read_text())
    view = get_profile("smoke").for_subtask("GraspCap").view_size
    assert meta["view_size"] == view
    # foveae of the same size cut from a view of another size: another scale, refused by name
    meta_path.write_text(json.dumps({**meta, "view_size": 2 * view}))
    assert m2r_main(["label", "auto", *data]) != 0
    err = capsys.readouterr().err
    assert f"of a {2 * view} px view" in err and "m2r label train" in err
    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "view_size"}))  # older: size only
    results = {r["episode_uid"]: r for r in m2r_json(capsys, "label", "auto", "--json", *data)}
    assert results[first]["skipped"] == "has manual labels" and results[second]["skipped"]
    for uid in rest:
        auto = read_labels(home, uid)
        assert auto.source == "auto" and len(auto.p_local) == auto.steps == results[uid]["steps"]
        assert results[uid]["truth_agreement"] is not None  # sim episodes: compared with ground truth
    assert read_labels(home, first).source == "manual"  # an auto label never replaces a hand mark

    # an episode whose auto labels switch local → global twice goes to review; the others do not
    flicker = [0, 0, 1, 1, 0, 1, 1, 0, 1] + [1] * (read_labels(home, rest[0]).steps - 9)
    write_labels(home, EpisodeLabels(rest[0], "auto", 10.0, flicker))
    for uid in rest[1:]:
        write_labels(
            home, EpisodeLabels(uid, "auto", 10.0, [0, 0, 1, 1] + [1] * (read_labels(home, uid).steps - 4))
        )
    rows = m2r_json(capsys, "label", "review", "--min-switches", "2", "--json", *data)
    assert [(r["episode_uid"], r["local_to_global"], r["switch_steps"]) for r in rows] == [
        (rest[0], 2, [4, 7])
    ]
    assert m2r_main(["label", "review", *data]) == 0
    assert rest[0] in capsys.readouterr().out

    # the label files are the GraspCap labels when ground truth is not used
    corpus = build_corpus(home, get_profile("smoke"), ("GraspCap",), labels="files")
    sources = corpus.label_sources["GraspCap"]
    assert sources == {first: "manual", second: "manual", **dict.fromkeys(rest, "auto")}
    split = corpus.train if first in corpus.train_uids else corpus.val
    ds = split["GraspCap"]
    rows = ds.table.episode_slice(first)
    # the label file covers every step; the dataset keeps the ones that move (its `step` says which)
    assert ds.phase[rows].tolist() == [float(manual.phase[k]) for k in ds.table.step[rows]]
    assert len(ds.table.step[rows]) > steps // 2


def test_unlabelled_episodes_stay_out_of_dual_action_and_bad_marks_are_refused(
    recorded_home: Path, tmp_path: Path, capsys
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    uids = [r.episode_uid for r in episodes_of(home)]
    with pytest.raises(DatasetError, match="no training steps"):
        build_corpus(home, get_profile("smoke"), ("GraspCap",), labels="files")
    # no-DA does not need labels
    assert len(
        build_corpus(home, get_profile("smoke"), ("GraspCap",), labels="files", ablation="no-da").train
    )
    assert (
        m2r_main(["label", "mark", "--episode", uids[0], "--switch-step", "100000", "--data", str(home)]) == 1
    )
    assert "outside the episode" in capsys.readouterr().err
    assert m2r_main(["label", "train", "--profile", "smoke", "--data", str(home)]) == 1
    assert "no manual labels" in capsys.readouterr().err
    assert m2r_main(["label", "mark", "--episode", "zz", "--switch-step", "1", "--data", str(home)]) == 1
    assert "no committed episode" in capsys.readouterr().err
    # a label file written at another rate does not fit the steps: ignored and said so
    write_labels(home, EpisodeLabels(uids[0], "manual", 20.0, [0, 1]))
    corpus = build_corpus(home, get_profile("smoke"), ("GraspCap",), labels="auto")
    assert corpus.label_sources["GraspCap"][uids[0]] == "truth"
    corpus = build_corpus(home, get_profile("smoke"), ("GraspCap",), labels="files", ablation="no-da")
    assert any("label file ignored" in n for n in corpus.notes)
