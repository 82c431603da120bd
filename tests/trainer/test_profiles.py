"""Training profiles: every profile builds every subtask's networks, image sizes and their checks,
a subtask's own view and fovea sizes (trainer.profiles)."""

from __future__ import annotations

import pytest
import torch

from services.common.errors import ConfigError
from trainer.policy_spec import ABLATIONS, SUBTASKS, subtask_spec
from trainer.profiles import PROFILES, get_profile


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_every_profile_builds_every_subtask(name: str) -> None:
    p = get_profile(name)
    assert p.fovea_size * 2 == p.global_size and p.view_size % p.global_size == 0
    for ablation in ABLATIONS:
        for subtask in SUBTASKS:
            nets = subtask_spec(subtask, ablation).build(p)
            assert set(nets) == set(subtask_spec(subtask, ablation).roles)
    assert get_profile(name, epochs=1).epochs == 1


def test_a_subtask_may_have_its_own_view_and_fovea_sizes() -> None:
    p = get_profile("smoke", subtask_views=(("GraspCap", 64, 32),))
    cap, bottle = p.for_subtask("GraspCap"), p.for_subtask("GraspBottle")
    assert (cap.view_size, cap.fovea_size, cap.global_size) == (64, 32, 32) and bottle is p
    assert p.network_config("local_action", subtask="GraspCap").fovea_size == 32
    assert p.network_config("classifier", subtask="GraspCap").fovea_size == 32
    assert p.network_config("global_action", subtask="GraspBottle").fovea_size == 16
    assert p.network_config("gaze_mdn", subtask="GraspCap").image_size == 32  # the global view stays
    nets = subtask_spec("GraspCap").build(p)
    out = nets["local"](torch.rand(1, 2, 3, 32, 32))
    assert out.shape == (1, 7)
    with pytest.raises(ConfigError, match=r"multiple of the global view.*its GraspCap views"):
        get_profile("smoke", subtask_views=(("GraspCap", 48, 16),))
    with pytest.raises(ConfigError, match="unknown subtask 'Pour'"):
        get_profile("smoke", subtask_views=(("Pour", 64, 32),))
    with pytest.raises(ConfigError, match="names a subtask twice"):
        get_profile("smoke", subtask_views=(("GraspCap", 64, 32), ("GraspCap", 64, 16)))


def test_a_profile_whose_view_cannot_make_its_global_view_is_refused() -> None:
    assert get_profile("paper").view_size == 256 and get_profile("cpu", view_size=128).view_size == 128
    with pytest.raises(ConfigError, match="multiple of the global view"):
        get_profile("cpu", view_size=96)
    with pytest.raises(ConfigError, match="hold the 32 px fovea"):
        get_profile("cpu", global_size=16, view_size=16)
