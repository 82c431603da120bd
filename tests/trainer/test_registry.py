"""The model registry: immutable signed versions, verification that names the bad file, aliases, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import stat
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from services.cli import main as cli
from services.common.errors import ConfigError
from services.kinematics.state import encode10
from tests.trainer.conftest import POLICY, make_version
from trainer.policy import Policy
from trainer.profiles import get_profile
from trainer.registry import aliases, signing, store
from trainer.registry.announce import (
    build_announcement,
    check_announcement,
    decode_announcement,
    encode_announcement,
)
from trainer.registry.errors import IntegrityError, RegistryError, SignatureError

SMOKE_ROWS = get_profile("smoke").wrench_rows  # the force net's F/T rows


def trusted(home: Path) -> list[signing.PublicKey]:
    return signing.trusted_keys(home / "keys")


def writable(path: Path) -> None:
    """Undo the registry's read-only modes so a test can tamper with a version."""
    os.chmod(path, 0o755)
    for p in path.iterdir():
        os.chmod(p, 0o644)


def flip_byte(path: Path, offset: int = -1) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


def test_write_then_load_verifies_and_rebuilds_the_networks(home: Path) -> None:
    path = make_version(home)
    assert path == home / "models" / POLICY / "v0001"
    v = store.load_version(path, trusted(home))
    assert (v.policy, v.version) == (POLICY, "v0001")
    assert set(v.network_names) == {"GraspBottle.gaze", "GraspBottle.global"}
    names = {e["path"] for e in v.manifest["files"]}
    assert names == {
        "GraspBottle.gaze.safetensors",
        "GraspBottle.global.safetensors",
        "config.json",
        "normalization.json",
        "metrics.json",
        "provenance.json",
    }
    assert sorted(p.name for p in path.iterdir()) == sorted([*names, "manifest.json", "manifest.sig"])
    assert v.provenance.shards[0].episode_uid == "ep-0001" and v.provenance.profile == "smoke"
    assert v.provenance.code_version  # git describe or the package version
    assert v.metrics == {"GraspBottle.gaze/val_loss": 0.5, "GraspBottle.global/val_loss": 0.5}
    net = v.build("GraspBottle.global")
    assert not net.training and all(
        torch.equal(t, v.weights["GraspBottle.global"][k]) for k, t in net.state_dict().items()
    )
    # immutable: read-only files in a read-only directory, and `latest` points at it
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o444 for p in path.iterdir())
    assert stat.S_IMODE(path.stat().st_mode) == 0o555
    assert aliases.resolve(home / "models", POLICY, "latest") == "v0001"
    assert not [p for p in (home / "models" / POLICY).iterdir() if p.name.startswith(".tmp")]


def test_versions_number_up_and_never_collide(home: Path) -> None:
    make_version(home)
    paths: list[Path] = []
    threads = [threading.Thread(target=lambda: paths.append(make_version(home))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(p.name for p in paths) == ["v0002", "v0003", "v0004"]
    assert store.list_versions(home / "models", POLICY) == ["v0001", "v0002", "v0003", "v0004"]
    assert aliases.resolve(home / "models", POLICY, "latest") == "v0004"


@pytest.mark.parametrize("name", ["GraspBottle.global.safetensors", "config.json", "normalization.json"])
def test_a_flipped_byte_is_rejected_naming_the_file(home: Path, name: str) -> None:
    path = make_version(home)
    writable(path)
    flip_byte(path / name, offset=len((path / name).read_bytes()) // 2)
    with pytest.raises(IntegrityError, match=rf"{path / name}: sha256 .* does not match the manifest"):
        store.load_version(path, trusted(home))


def test_a_bad_signature_is_rejected(home: Path, tmp_path: Path) -> None:
    path = make_version(home)
    # a key this machine does not trust
    stranger = signing.load_or_create_signer(tmp_path / "stranger")
    with pytest.raises(
        SignatureError, match=r"manifest.sig: the signature does not verify with any trusted key"
    ):
        store.load_version(path, [stranger.public])
    with pytest.raises(SignatureError, match="no trusted public keys"):
        store.load_version(path, [])
    # the manifest edited (e.g. to bless a swapped weight file): its signature no longer holds
    writable(path)
    manifest = json.loads((path / "manifest.json").read_bytes())
    manifest["files"][0]["sha256"] = "0" * 64
    (path / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    with pytest.raises(SignatureError, match=rf"{path / 'manifest.sig'}"):
        store.load_version(path, trusted(home))
    (path / "manifest.sig").unlink()
    with pytest.raises(SignatureError, match=r"manifest\.sig: missing"):
        store.load_version(path, trusted(home))


def test_a_version_signed_by_another_trainer_verifies_once_its_key_is_trusted(
    home: Path, tmp_path: Path
) -> None:
    path = make_version(home)
    robot_keys = tmp_path / "robot" / "keys"
    (robot_keys / "trusted").mkdir(parents=True)
    shutil.copy(home / "keys" / "trainer-ed25519.pub", robot_keys / "trusted" / "trainer-a.pub")
    v = store.load_version(path, signing.trusted_keys(robot_keys))
    assert v.signer_key_id == signing.load_or_create_signer(home / "keys").key_id
    assert not (robot_keys / "trainer-ed25519.key").exists()  # verifying never makes a key


def test_extra_missing_and_renamed_files_are_rejected(home: Path) -> None:
    path = make_version(home)
    writable(path)
    (path / "evil.py").write_text("import os")
    with pytest.raises(IntegrityError, match=r"evil.py: not in the manifest"):
        store.verify_version(path, trusted(home))
    (path / "evil.py").unlink()
    (path / "metrics.json").unlink()
    with pytest.raises(IntegrityError, match=r"metrics.json: listed in the manifest but missing"):
        store.verify_version(path, trusted(home))


def test_a_version_copied_under_another_name_is_rejected(home: Path) -> None:
    path = make_version(home)
    fake = path.parent / "v0009"
    shutil.copytree(path, fake)
    with pytest.raises(IntegrityError, match="signed for bottle-cap/v0001, found as bottle-cap/v0009"):
        store.verify_version(fake, trusted(home))
    writable(fake)
    shutil.rmtree(fake)


def test_promote_and_rollback(home: Path) -> None:
    root = home / "models"
    for _ in range(3):
        make_version(home)
    keys = trusted(home)
    with pytest.raises(RegistryError, match="no 'promoted' version"):
        aliases.resolve(root, POLICY, "promoted")
    with pytest.raises(RegistryError, match="nothing is promoted"):
        aliases.rollback(root, POLICY, keys)
    assert aliases.promote(root, POLICY, "1", keys)["version"] == "v0001"
    with pytest.raises(RegistryError, match="v0001 was the first promoted"):
        aliases.rollback(root, POLICY, keys)
    aliases.promote(root, POLICY, "v0003", keys)
    aliases.promote(root, POLICY, "latest", keys)  # already promoted: no new history entry
    record = aliases.promote(root, POLICY, "v0002", keys)
    assert record["version"] == "v0002" and record["previous"] == ["v0001", "v0003"]
    assert aliases.rollback(root, POLICY, keys)["version"] == "v0003"
    assert aliases.rollback(root, POLICY, keys)["version"] == "v0001"
    assert aliases.resolve(root, POLICY, "promoted") == "v0001"
    assert aliases.resolve(root, POLICY, "latest") == "v0003"
    with pytest.raises(RegistryError, match="no version v0007"):
        aliases.promote(root, POLICY, "v0007", keys)
    # a tampered version is never promoted
    v2 = root / POLICY / "v0002"
    writable(v2)
    flip_byte(v2 / "GraspBottle.gaze.safetensors")
    with pytest.raises(IntegrityError, match=r"GraspBottle\.gaze\.safetensors"):
        aliases.promote(root, POLICY, "v0002", keys)
    assert aliases.resolve(root, POLICY, "promoted") == "v0001"


def test_rebuilt_networks_compute_what_the_written_ones_did(home: Path) -> None:
    from tests.trainer.test_networks import fake_batch
    from trainer.networks.force_net import ForceNet
    from trainer.profiles import get_profile

    torch.manual_seed(3)
    net = ForceNet(get_profile("smoke").network_config("force_net")).eval()
    path = store.write_version(
        home / "models",
        POLICY,
        {"Rotate.force": net},
        signer=signing.load_or_create_signer(home / "keys"),
        normalization={},
        metrics={},
        provenance=store.Provenance(profile="smoke"),
    )
    twin = store.load_version(path, trusted(home)).build("Rotate.force")
    batch = fake_batch(32, 16, get_profile("smoke").wrench_rows)
    assert twin.config == net.config
    assert torch.equal(twin.loss(batch)[0], net.loss(batch)[0])


def test_writing_refuses_bad_metrics_and_names(home: Path) -> None:
    from trainer.networks.classifier import Classifier, ClassifierConfig

    net = Classifier(ClassifierConfig(fovea_size=16, conv_channels=(4,), mlp_hidden=8))
    signer = signing.load_or_create_signer(home / "keys")
    common = dict(signer=signer, normalization={}, provenance=store.Provenance())
    with pytest.raises(RegistryError, match="finite"):
        store.write_version(home / "models", POLICY, {"c": net}, metrics={"loss": float("nan")}, **common)
    with pytest.raises(RegistryError, match="network name"):
        store.write_version(home / "models", POLICY, {"../c": net}, metrics={}, **common)
    with pytest.raises(RegistryError, match="not a valid name"):
        store.write_version(home / "models", "bad/policy", {"c": net}, metrics={}, **common)
    assert store.list_versions(home / "models", POLICY) == []


def test_announcement_describes_the_version(home: Path) -> None:
    path = make_version(home, parent="v0000")
    keys = trusted(home)
    ann = decode_announcement(encode_announcement(build_announcement(path, keys)))
    manifest_bytes = (path / "manifest.json").read_bytes()
    assert (ann.policy, ann.version) == (POLICY, "v0001")
    assert {f.path for f in ann.files} == {e["path"] for e in json.loads(manifest_bytes)["files"]}
    assert ann.signature == (path / "manifest.sig").read_bytes()
    assert ann.provenance.profile == "smoke" and ann.provenance.parent_version == "v0000"
    assert ann.provenance.shards[0].station == "station-a"
    assert dict(ann.metrics) == {"GraspBottle.gaze/val_loss": 0.5, "GraspBottle.global/val_loss": 0.5}
    check_announcement(ann, manifest_bytes, keys)
    with pytest.raises(IntegrityError, match="manifest sha256"):
        check_announcement(ann, manifest_bytes + b" ", keys)


def test_a_version_with_a_sharper_view_cuts_its_foveae_from_it(home: Path) -> None:
    from trainer.networks.foveation import foveate, global_from_view
    from trainer.profiles import get_profile

    path = make_version(home, subtasks=("GraspBottle",), profile=get_profile("smoke", view_size=64))
    mv = store.load_version(path, trusted(home))
    policy = Policy(mv)
    assert (policy.view_size, policy.global_size, policy.fovea_size) == (64, 32, 16)
    view = torch.rand(2, 3, 64, 64)
    state7 = np.array([0.4, 0.1, 0.2, 3.1, 0.0, 1.5, 0.04])
    out = policy.act("GraspBottle", view, state7)
    # the chain by hand: gaze on the 32² block means, the fovea at the 64² view's own pixels
    gaze = policy.nets["GraspBottle.gaze"].predict(global_from_view(view[None], 32))
    fovea = foveate(view[None], gaze, 16)
    state = policy.norm.normalize("state", torch.as_tensor(encode10(state7), dtype=torch.float32)[None])
    raw = policy.nets["GraspBottle.global"](fovea, state, gaze)
    expected = policy.norm.denormalize("action", raw)[0].detach().numpy()
    assert np.allclose(out.gaze, gaze[0].numpy()) and np.allclose(out.action7, expected, atol=1e-6)
    with pytest.raises(ValueError, match="must be 64×64"):
        policy.act("GraspBottle", torch.rand(2, 3, 32, 32), state7)
    # a version written before view_size existed cuts its foveae from the global view
    del mv.config["image"]["view_size"]
    assert Policy(mv).view_size == 32


def test_a_version_whose_graspcap_has_its_own_view_size_takes_each_subtask_at_its_size(home: Path) -> None:
    from trainer.networks.foveation import foveate, global_from_view
    from trainer.profiles import get_profile

    profile = get_profile("smoke", subtask_views=(("GraspCap", 64, 32),))
    path = make_version(home, subtasks=("GraspBottle", "GraspCap"), profile=profile)
    mv = store.load_version(path, trusted(home))
    assert mv.config["subtasks"]["GraspCap"]["view_size"] == 64
    assert "view_size" not in mv.config["subtasks"]["GraspBottle"]  # the version's, as before
    policy = Policy(mv)
    assert (policy.view_size_for("GraspBottle"), policy.fovea_size_for("GraspBottle")) == (32, 16)
    assert (policy.view_size_for("GraspCap"), policy.fovea_size_for("GraspCap")) == (64, 32)
    state7 = np.array([0.4, 0.1, 0.2, 3.1, 0.0, 1.5, 0.04])
    view = torch.rand(2, 3, 64, 64)
    out = policy.act("GraspCap", view, state7, route="local")
    gaze = policy.nets["GraspCap.gaze"].predict(global_from_view(view[None], 32))
    raw = policy.nets["GraspCap.local"](foveate(view[None], gaze, 32))  # a 32² fovea of the 64² view
    expected = policy.norm.denormalize("action", raw)[0].detach().numpy()
    assert np.allclose(out.action7, expected, atol=1e-6)
    assert policy.act("GraspBottle", torch.rand(2, 3, 32, 32), state7).action7.shape == (7,)
    with pytest.raises(ValueError, match="GraspCap's view must be 64×64"):
        policy.act("GraspCap", torch.rand(2, 3, 32, 32), state7)
    mv.config["subtasks"]["GraspCap"]["fovea_size"] = 96  # a config that cannot run is refused on load
    with pytest.raises(ConfigError, match="GraspCap's 64 px view"):
        Policy(mv)


@pytest.mark.parametrize("ablation", ["none", "no-gaze"])
def test_a_loaded_version_acts_for_every_subtask(home: Path, ablation: str) -> None:
    path = make_version(home, subtasks=("GraspBottle", "GraspCap", "Rotate"), ablation=ablation)
    policy = Policy(store.load_version(path, trusted(home)))
    view = torch.rand(2, 3, 32, 32)
    state7 = np.array([0.4, 0.1, 0.2, 3.1, 0.0, 1.5, 0.04])
    for subtask in ("GraspBottle", "GraspCap", "Rotate"):
        out = policy.act(subtask, view, state7, wrench=np.random.default_rng(0).normal(size=(SMOKE_ROWS, 12)))
        assert out.action7.shape == (7,) and np.isfinite(out.action7).all()
        if ablation == "none":
            assert out.gaze.shape == (2, 2) and np.all(np.abs(out.gaze) <= 1)
            expected = {"GraspBottle": {"global"}, "GraspCap": {"global", "local"}, "Rotate": {"force"}}[
                subtask
            ]
            assert out.route in expected
        else:
            assert out.route == "no_gaze" and out.gaze is None
    cap = policy.act("GraspCap", view, state7)
    assert ablation != "none" or 0.0 <= cap.p_local <= 1.0
    with pytest.raises(ValueError, match="F/T window"):
        policy.act("Rotate", view, state7)


# -- the CLI ------------------------------------------------------------------------------------------------


def models(home: Path, *args: str) -> int:
    return cli.main(["models", "--home", str(home), *args])


def test_cli_ls_show_promote_rollback(router, home: Path, capsys) -> None:
    make_version(home)
    make_version(home, parent="v0001")
    to_router = ("--connect", router.endpoint, "--fleet", "test")  # promote and rollback announce there
    assert models(home, "ls", "--json") == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["version"] for r in rows] == ["v0001", "v0002"]
    assert rows[1]["aliases"] == ["latest"] and rows[1]["parent_version"] == "v0001"
    assert models(home, "promote", "1", *to_router) == 0
    assert "'promoted' is now v0001" in capsys.readouterr().out
    assert models(home, "promote", "latest", "--json", *to_router) == 0
    assert json.loads(capsys.readouterr().out)["previous"] == ["v0001"]
    assert models(home, "ls") == 0
    text = capsys.readouterr().out
    assert "v0002" in text and "latest,promoted" in text and "GraspBottle.gaze/val_loss=0.5" in text
    assert models(home, "show", "promoted", "--json") == 0
    shown = json.loads(capsys.readouterr().out)
    assert (
        shown["version"] == "v0002"
        and shown["verified"]
        and shown["networks"]["GraspBottle.gaze"] == "gaze_mdn"
    )
    assert models(home, "show", "v0002") == 0
    assert "verified, signed by" in capsys.readouterr().out
    assert models(home, "rollback", *to_router) == 0
    assert "'promoted' is now v0001" in capsys.readouterr().out
    assert models(home, "rollback", *to_router) == 2
    assert "first promoted" in capsys.readouterr().err
    assert models(home, "show", "v0042") == 2
    assert "no version v0042" in capsys.readouterr().err


def test_cli_verify_names_the_bad_file(home: Path, capsys) -> None:
    path = make_version(home)
    assert models(home, "verify", "latest") == 0
    assert "verified" in capsys.readouterr().out
    writable(path)
    flip_byte(path / "GraspBottle.global.safetensors")
    assert models(home, "verify", "1", "--json") == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out)["verified"] is False
    assert "GraspBottle.global.safetensors: sha256" in captured.err


def test_cli_key_prints_the_public_key(home: Path, capsys) -> None:
    assert models(home, "key", "--json") == 0
    info = json.loads(capsys.readouterr().out)
    assert info["pem"].startswith("-----BEGIN PUBLIC KEY-----")
    assert stat.S_IMODE((home / "keys" / "trainer-ed25519.key").stat().st_mode) == 0o600
    assert signing.load_public_key(Path(info["path"])).key_id == info["key_id"]


def test_cli_asks_for_a_policy_when_there_are_several(home: Path, capsys) -> None:
    make_version(home)
    (home / "models" / "other-policy").mkdir()
    assert models(home, "show", "1") == 2
    assert "pick one with --policy" in capsys.readouterr().err
    assert models(home, "show", "1", "--policy", POLICY, "--json") == 0


def test_fine_tuning_across_a_change_of_a_subtasks_view_size_starts_its_fovea_nets_afresh(home: Path) -> None:
    """The same 16² fovea cut from a 64² view instead of a 32² one shows the scene at half the scale: the
    nets that read it start fresh, the gaze MDN (which sees the unchanged global view) and the other
    subtasks' nets are fine-tuned from the parent."""
    from trainer.jobs import load_parent
    from trainer.policy_spec import policy_specs

    subtasks = ("GraspBottle", "GraspCap")
    make_version(home, subtasks=subtasks)
    specs = policy_specs("none", subtasks)
    assert not load_parent(home, POLICY, "latest", get_profile("smoke"), specs).skipped
    sharper = get_profile("smoke", subtask_views=(("GraspCap", 64, 16),))
    parent = load_parent(home, POLICY, "latest", sharper, specs)
    assert sorted(parent.skipped) == ["GraspCap.classifier", "GraspCap.global", "GraspCap.local"]
    assert {"GraspCap.gaze", "GraspBottle.gaze", "GraspBottle.global"} == set(parent.weights)
