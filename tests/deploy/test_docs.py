"""docs/deploy.md's commands are the ones the units and the tests run, and they all work here.

The machine blocks themselves run in conftest.deploy (every test of test_tls_acl uses their result); this
module checks what that cannot: the doc's other commands parse, and the doc, the units and the files agree.
"""

from __future__ import annotations

import re
from pathlib import Path

from services.cli.main import COMMANDS
from tests.conftest import REPO
from tests.deploy import docs
from tests.deploy.conftest import MACHINES, Deployment, reroot
from tests.deploy.test_systemd import built, parses
from tests.deploy.units import INSTANCE, UNIT_DIR, exec_start, service_files, unit_files


def test_the_blocks_the_tests_run_are_marked_in_the_doc() -> None:
    marked = [b.name for b in docs.blocks() if b.name]
    assert sorted(marked) == sorted(["certs", "router-run", *MACHINES])
    assert all(b.lang == "sh" for b in docs.blocks())


def test_every_unit_command_is_in_the_doc() -> None:
    """What each unit runs is what the doc says it runs (a template with the doc's instance)."""
    documented = {tuple(c) for c in docs.m2r_commands() + docs.inline_m2r_commands()}
    for path in service_files():
        assert tuple(exec_start(path)) in documented, f"docs/deploy.md never shows {path.name}'s command"


def test_the_router_command_the_tests_run_is_the_units() -> None:
    (command,) = docs.m2r_commands(docs.block("router-run").body)
    assert command == exec_start(UNIT_DIR / "m2r-router.service")


def test_every_m2r_command_in_the_doc_parses() -> None:
    commands = docs.m2r_commands() + docs.inline_m2r_commands()
    assert len(commands) >= 8
    for args in commands:
        assert args[0] in {c.name for c in COMMANDS}, f"m2r has no subcommand {args[0]!r}"
        if args[0] == "trainer" and not built("trainer"):
            args = [a for a in args if a != "--once"]  # lands with the retraining service (issue 5)
        assert parses(args), f"`m2r {' '.join(args)}` (docs/deploy.md) does not parse"


def test_every_repository_path_in_the_doc_exists() -> None:
    text = docs.DOC.read_text()
    paths = set(re.findall(r"(?<![\w/])deploy/[\w./@-]*[\w@]", text))
    assert len(paths) > 20
    for path in sorted(paths):
        assert (REPO / path).exists(), f"docs/deploy.md names {path}, which does not exist"
    links = re.findall(r"\]\(([^)#:]+)\)", text)
    for link in links:
        assert (docs.DOC.parent / link).exists(), f"docs/deploy.md links to {link}, which does not exist"


def test_every_unit_is_installed_and_enabled_by_the_doc(deployment: Deployment) -> None:
    installed = {p.name for p in (deployment.root / "etc" / "systemd" / "system").iterdir()}
    assert installed == {p.name for p in unit_files()}
    log = (deployment.root / "systemctl.log").read_text().splitlines()
    assert log.count("daemon-reload") == len(MACHINES)
    enabled = {name for line in log if line.startswith("enable --now ") for name in line.split()[2:]}
    templates = {n.replace(f"@{INSTANCE}", "@") for n in enabled}
    for unit in unit_files():
        stem = unit.name.removesuffix(".service")
        if unit.name != "m2r-trainer.service":  # started by the timer, not enabled
            assert stem in templates or unit.name in templates, f"the doc never enables {unit.name}"
    assert templates - {u.name.removesuffix(".service") for u in unit_files()} <= {"m2r-trainer.timer"}


def test_every_unit_config_is_installed_by_the_doc(deployment: Deployment) -> None:
    """The --config file each unit names is put in place by the doc's blocks, with its json5 and certs."""
    for path in service_files():
        args = exec_start(path)
        toml = Path(reroot(args[args.index("--config") + 1], deployment.root))
        (json5,) = re.findall(r'config_file = "([^"]+)"', toml.read_text())
        certs = re.findall(r'"(/[^"]+\.pem)"', Path(json5).read_text())
        assert len(set(certs)) == 3, f"{json5}: expected a CA, a certificate and a key"
        for cert in certs:
            assert Path(cert).is_file(), f"{path.name}: {json5} names {cert}, which the doc never installs"
