"""Pictures and the `m2r sim` command: the human hand shows in the master view and not in the robot's."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from services.cli.main import main
from services.sim.human_mjcf import HUMAN_PREFIX, SKIN_RGBA
from services.sim.picture import stereo_at


def _skin_pixels(rgb: np.ndarray) -> int:
    skin = np.asarray(SKIN_RGBA[:3]) * 255
    hsv_dist = np.linalg.norm(
        rgb.astype(float) / np.maximum(rgb.max(-1, keepdims=True), 1) - skin / skin.max(), axis=-1
    )
    return int(np.sum((hsv_dist < 0.08) & (rgb.max(-1) > 60)))


@pytest.fixture(scope="module")
def pictures() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {v: stereo_at(v, "A", seed=0, at_s=5.0) for v in ("master", "robot")}


def test_the_master_view_shows_the_hand_and_the_robot_view_does_not(pictures) -> None:
    for eye in (0, 1):
        assert _skin_pixels(pictures["master"][eye]) > 800
        assert _skin_pixels(pictures["robot"][eye]) < 20


def test_segmentation_finds_the_human_geoms_in_the_master_view() -> None:
    from services.sim.render import StereoRenderer
    from services.sim.rig import RigConfig, SimRig

    with SimRig(RigConfig(render=False)) as rig:
        for _ in rig.episode(0):
            if rig.world.time_s > 5.0:
                break
        renderer = StereoRenderer(rig.world.model)
        seg = renderer.segmentation(rig.world.data, "left")
        renderer.close()
        names = {rig.world.model.geom(int(g)).name for g in np.unique(seg) if g >= 0}
    assert any(n.startswith(HUMAN_PREFIX) for n in names)


def test_cli_render_writes_a_side_by_side_stereo_png(tmp_path) -> None:
    out = tmp_path / "robot.png"
    assert main(["sim", "render", "--variant", "robot", "--at-s", "1.0", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (256, 2 * 256 + 4, 3)


def test_cli_render_paints_the_arms_out_of_both_variants_alike(tmp_path) -> None:
    pictures = {}
    for variant in ("master", "robot"):
        out = tmp_path / f"{variant}.png"
        args = ["sim", "render", "--variant", variant, "--at-s", "7.5", "--mask", "--out", str(out)]
        assert main(args) == 0
        pictures[variant] = cv2.imread(str(out)).astype(int)
    # the hands are painted out (a sliver of the right thumb's tip stays: 0.1 % of the view)
    assert _skin_pixels(pictures["master"][..., ::-1].astype(np.uint8)) < 200
    assert np.abs(pictures["master"] - pictures["robot"]).mean() < 1.0  # grey levels: alike
    assert main(["sim", "render", "--full", "--mask", "--out", str(tmp_path / "x.png")]) == 2


def test_cli_demo_check_prints_per_subtask_and_cumulative_success(capsys) -> None:
    assert main(["sim", "demo-check", "--bottle", "B", "--episodes", "1", "--seed", "3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bottle"] == "B" and report["variant"] == "master" and report["episodes"] == 1
    assert set(report["cumulative"]) == {"GraspBottle", "GraspCap", "Rotate"}
    assert (
        report["cumulative"]["Rotate"]
        <= report["cumulative"]["GraspCap"]
        <= report["cumulative"]["GraspBottle"]
    )
