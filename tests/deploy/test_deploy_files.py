"""The files of deploy/ as data: the TOMLs validate, one fleet name throughout, the access-control list is
what docs/deploy.md's table says, and make-test-ca.sh issues what the list matches."""

from __future__ import annotations

import ipaddress
import json
import re
import stat
import subprocess
import tomllib
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.common.config import SECTIONS, load_service_config, section_schema
from tests.conftest import REPO

DEPLOY = REPO / "deploy"
FLEET = "lab"
TOMLS = sorted((DEPLOY / "config").glob("*.toml")) + sorted((DEPLOY / "stations").glob("*.toml"))
CLIENTS = sorted((DEPLOY / "zenoh").glob("client-*.json5"))
WRITES = {"put", "delete", "declare_queryable", "reply", "liveliness_token"}


def acl() -> dict:
    return json.loads(zenoh.Config.from_file(DEPLOY / "zenoh" / "router.json5").get_json("access_control"))


def section_of(path: Path) -> str:
    return "master" if path.parent.name == "stations" else path.stem


@pytest.mark.parametrize("path", TOMLS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_toml_validates_and_holds_only_sections_with_settings(path: Path) -> None:
    section = section_of(path)
    data = tomllib.loads(path.read_text())
    assert data["fleet"] == FLEET
    schema = section_schema(section)
    assert schema is not None  # every deployed service has a settings section
    cfg = load_service_config(path, section, schema)
    assert cfg.common.fleet == FLEET
    assert set(data) - {"fleet", "zenoh"} <= {section} and section in SECTIONS
    # Which Zenoh config it uses, and how it reaches the router.
    zenoh_table = data.get("router" if section == "router" else "zenoh")
    assert zenoh_table["config_file"].startswith("/etc/m2r/zenoh/")
    assert (DEPLOY / "zenoh" / Path(zenoh_table["config_file"]).name).is_file()
    if section == "router":
        assert data["router"]["listen"] == ["tls/0.0.0.0:7447"]
    else:
        assert data["zenoh"]["connect"] == ["tls/router.lab.example:7447"]
    if section == "robot":  # a real cell, following the promoted alias, under its certificate's name
        robot = cfg.service
        assert (robot.backend, robot.policy, robot.robot_id) == ("ur5", "promoted", "robot-1")
        assert zenoh_table["config_file"].endswith(f"client-{robot.robot_id}.json5")
    if section == "master":
        assert data["master"]["station"] == path.stem
        assert zenoh_table["config_file"].endswith(f"client-{path.stem}.json5")


def test_every_zenoh_file_is_valid_json5_with_mutual_tls() -> None:
    router = zenoh.Config.from_file(DEPLOY / "zenoh" / "router.json5")
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(router.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "/etc/m2r/certs/ca.pem"
    assert len(CLIENTS) == 6
    for path in CLIENTS:
        name = path.stem.removeprefix("client-")
        cfg = zenoh.Config.from_file(path)
        assert json.loads(cfg.get_json("mode")) == "client"
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
        tls = json.loads(cfg.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        assert tls["connect_certificate"] == f"/etc/m2r/certs/{name}.pem"
        assert tls["connect_private_key"] == f"/etc/m2r/certs/{name}-key.pem"


def test_the_acl_is_consistent_and_names_one_fleet() -> None:
    a = acl()
    assert a["enabled"] is True and a["default_permission"] == "deny"
    rules = {r["id"]: r for r in a["rules"]}
    subjects = {s["id"]: s for s in a["subjects"]}
    assert len(rules) == len(a["rules"]) and len(subjects) == len(a["subjects"])
    used_rules = {r for p in a["policies"] for r in p["rules"]}
    used_subjects = {s for p in a["policies"] for s in p["subjects"]}
    assert used_rules == set(rules) and used_subjects == set(subjects)
    for rule in rules.values():
        assert len(rule["flows"]) == 1, f"{rule['id']}: one flow per rule"
        assert all(k.startswith(f"m2r/{FLEET}/") for k in rule["key_exprs"]), rule["id"]
    # Every client config is a subject, by its certificate's common name, and nothing else is.
    names = {p.stem.removeprefix("client-") for p in CLIENTS}
    assert {cn for s in subjects.values() for cn in s["cert_common_names"]} == names
    # Every station has the five rules docs/deploy.md says to copy, all about its own keys.
    stations = sorted(n for n in names if n.startswith("station-"))
    assert stations == ["station-1", "station-2"]
    for station in stations:
        own = [r for r in rules if r.startswith(f"{station}-")]
        assert len(own) == 5
        assert all(station in k for r in own for k in rules[r]["key_exprs"])


def write_surface(a: dict) -> dict[str, set[tuple[str, str]]]:
    """Per certificate CN: the (message, key expression) pairs it may send in that write or announce."""
    rules = {r["id"]: r for r in a["rules"]}
    cns = {s["id"]: s["cert_common_names"] for s in a["subjects"]}
    surface: dict[str, set[tuple[str, str]]] = {}
    for policy in a["policies"]:
        allowed = {
            (m, k)
            for r in policy["rules"]
            if rules[r]["permission"] == "allow" and rules[r]["flows"] == ["ingress"]
            for m in rules[r]["messages"]
            if m in WRITES
            for k in rules[r]["key_exprs"]
        }
        for subject in policy["subjects"]:
            for cn in cns[subject]:
                surface.setdefault(cn, set()).update(allowed)
    return surface


def test_each_role_may_write_exactly_what_the_doc_says() -> None:
    """docs/deploy.md's table, as data: what each certificate may publish, serve or announce."""

    def station(n: str) -> set[tuple[str, str]]:
        own = f"m2r/lab/master/{n}/**"
        return {("put", own), ("declare_queryable", own), ("reply", own)} | {
            ("liveliness_token", f"m2r/lab/alive/master/{n}")
        }

    models = "m2r/lab/models/**"
    assert write_surface(acl()) == {
        "station-1": station("station-1"),
        "station-2": station("station-2"),
        "ingest": {
            ("put", "m2r/lab/ingest/ack/*"),
            ("put", "m2r/lab/ingest/status"),
            ("liveliness_token", "m2r/lab/alive/ingest/*"),
        },
        "trainer": {
            ("put", models),
            ("declare_queryable", models),
            ("reply", models),
            ("liveliness_token", "m2r/lab/alive/trainer/*"),
        },
        "robot-1": {("put", "m2r/lab/robot/robot-1/**"), ("liveliness_token", "m2r/lab/alive/robot/robot-1")},
        "dashboard": {("liveliness_token", "m2r/lab/alive/dashboard/*")},
    }


def test_only_the_trainer_escapes_the_model_deny() -> None:
    a = acl()
    deny = next(r for r in a["rules"] if r["id"] == "deny-model-writes")
    assert deny["permission"] == "deny" and deny["key_exprs"] == ["m2r/lab/models/**"]
    exempt = {s for p in a["policies"] if "deny-model-writes" not in p["rules"] for s in p["subjects"]}
    assert exempt == {"trainer"}


def test_make_test_ca_issues_the_common_names_the_acl_matches(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    script = DEPLOY / "certs" / "make-test-ca.sh"
    subprocess.run(
        [script, "-s", "3", "-r", "router.lab.example", "-r", "10.0.0.5", out],
        check=True,
        capture_output=True,
    )
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    expected = {"router", "ingest", "trainer", "robot-1", "dashboard", "station-1", "station-2", "station-3"}
    assert {p.stem for p in out.glob("*.pem") if not p.stem.endswith("-key")} == expected | {"ca"}
    for name in expected:
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {"localhost", name} <= set(san.get_values_for_type(x509.DNSName))
        assert ipaddress.ip_address("127.0.0.1") in san.get_values_for_type(x509.IPAddress)
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(usage)
        assert stat.S_IMODE((out / f"{name}-key.pem").stat().st_mode) == 0o600
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router.lab.example" in san.get_values_for_type(x509.DNSName)
    assert ipaddress.ip_address("10.0.0.5") in san.get_values_for_type(x509.IPAddress)
    # It never replaces a CA; -n adds a certificate signed by the one there.
    again = subprocess.run([script, out], capture_output=True, text=True)
    assert again.returncode == 1 and "refusing" in again.stderr
    subprocess.run([script, "-n", "station-4", out], check=True, capture_output=True)
    x509.load_pem_x509_certificate((out / "station-4.pem").read_bytes()).verify_directly_issued_by(ca)
    bad = subprocess.run([script, "-n", "a/b", out], capture_output=True, text=True)
    assert bad.returncode == 2


def test_the_production_ca_line_is_there() -> None:
    for path in (DEPLOY / "README.md", DEPLOY / "certs" / "make-test-ca.sh", REPO / "docs" / "deploy.md"):
        assert re.search(r"[Pp]roduction uses its\s+own CA", path.read_text()), path
