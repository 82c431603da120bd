"""The paper's networks: shapes, losses, the MDN's likelihood, the local net's structure, foveation."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from services.common.errors import ConfigError
from trainer import batch as K
from trainer.evaluate import predict_action
from trainer.networks import NETWORKS, action_mixture, build_network, network_record
from trainer.networks.classifier import Classifier, ClassifierConfig
from trainer.networks.force_net import ForceNet, ForceNetConfig, WrenchTransformerConfig, attention_rollout
from trainer.networks.foveation import crop_origin_px, foveate, global_from_view, normalised_from_px
from trainer.networks.gaze_mdn import GazeMDN, GazeMDNConfig
from trainer.networks.global_action import GlobalAction, GlobalActionConfig
from trainer.networks.local_action import LocalAction, LocalActionConfig, ResidualBlock
from trainer.networks.no_gaze import NoGaze, NoGazeConfig
from trainer.networks.spatial_softmax import SpatialSoftmax, SpatialSoftmaxConfig
from trainer.policy_spec import ABLATIONS, SUBTASKS, subtask_spec
from trainer.profiles import PROFILES, get_profile

B = 3


def fake_batch(global_size: int, fovea_size: int, window: int, b: int = B) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {
        K.GLOBAL_VIEW: torch.rand(b, 2, 3, global_size, global_size, generator=g),
        K.FOVEA: torch.rand(b, 2, 3, fovea_size, fovea_size, generator=g),
        K.GAZE: torch.rand(b, 2, 2, generator=g) * 2 - 1,
        K.STATE: torch.randn(b, 10, generator=g),
        K.WRENCH: torch.randn(b, window, 12, generator=g),
        K.ACTION: torch.randn(b, 7, generator=g),
        K.PHASE: (torch.rand(b, generator=g) > 0.5).float(),
    }


# -- every network: shapes, loss, gradients, rebuild from JSON --------------------------------------------


@pytest.mark.parametrize("kind", sorted(NETWORKS))
def test_every_network_loss_is_finite_and_reaches_every_parameter(kind: str) -> None:
    p = get_profile("smoke")
    torch.manual_seed(0)
    net = build_network(kind, p.network_config(kind, with_wrench=True))
    loss, metrics = net.loss(fake_batch(p.global_size, p.fovea_size, p.wrench_rows))
    assert loss.shape == () and torch.isfinite(loss)
    assert metrics and all(torch.isfinite(torch.as_tensor(v)) for v in metrics.values())
    loss.backward()
    missing = [n for n, q in net.named_parameters() if q.grad is None or not torch.isfinite(q.grad).all()]
    assert not missing, f"{kind}: no gradient for {missing}"


@pytest.mark.parametrize("kind", sorted(NETWORKS))
def test_every_network_rebuilds_from_its_json_record(kind: str) -> None:
    import json

    p = get_profile("smoke")
    net = build_network(kind, p.network_config(kind, with_wrench=True)).eval()
    record = json.loads(json.dumps(network_record(net)))
    twin = build_network(record["kind"], record["config"]).eval()
    twin.load_state_dict(net.state_dict())
    batch = fake_batch(p.global_size, p.fovea_size, p.wrench_rows)
    assert twin.config == net.config
    assert torch.equal(net.loss(batch)[0], twin.loss(batch)[0])


def test_unknown_config_keys_are_rejected() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'global_action\.colour'"):
        build_network("global_action", {"colour": "red"})
    with pytest.raises(ConfigError, match="unknown network kind"):
        build_network("gpt", {})


def test_paper_sizes_forward_shapes() -> None:
    p = PROFILES["paper"]
    assert (p.global_size, p.fovea_size, p.epochs, p.lr, p.weight_decay) == (256, 128, 300, 3e-5, 0.01)
    b = fake_batch(256, 128, p.wrench_rows, b=1)
    torch.manual_seed(0)
    gaze = GazeMDN(p.network_config("gaze_mdn"))
    assert gaze.predict(b[K.GLOBAL_VIEW]).shape == (1, 2, 2)
    assert gaze(b[K.GLOBAL_VIEW]).event_shape == (4,) and gaze.config.components == 8
    assert GlobalAction(p.network_config("global_action"))(b[K.FOVEA], b[K.STATE], b[K.GAZE]).shape == (1, 7)
    assert LocalAction(p.network_config("local_action"))(b[K.FOVEA]).shape == (1, 7)
    assert Classifier(p.network_config("classifier"))(b[K.FOVEA]).shape == (1,)
    assert ForceNet(p.network_config("force_net"))(b[K.FOVEA], b[K.WRENCH], b[K.STATE]).shape == (1, 7)
    assert NoGaze(p.network_config("no_gaze"))(b[K.GLOBAL_VIEW], b[K.STATE]).shape == (1, 7)


def test_mlps_are_200_node_fcs_in_the_paper_profile() -> None:
    p = PROFILES["paper"]
    for kind in ("global_action", "local_action", "force_net", "no_gaze"):
        net = build_network(kind, p.network_config(kind))
        hidden = [m.out_features for m in net.head if isinstance(m, nn.Linear)][:-1]
        assert hidden and set(hidden) == {200}, kind


def test_global_action_cnn_is_conv_relu_maxpool_stride_2() -> None:
    net = GlobalAction(GlobalActionConfig(fovea_size=32, conv_channels=(4, 8, 8)))
    layers = list(net.cnn.net)
    assert [type(m) for m in layers] == [nn.Conv2d, nn.ReLU, nn.MaxPool2d] * 3
    assert all(m.stride == 2 and m.kernel_size == 2 for m in layers if isinstance(m, nn.MaxPool2d))
    assert net.cnn.out_dim == 8 * 4 * 4


# -- local-action net: 1 conv (3×3, 32) + ReLU, 9 residual blocks, a max-pool after every second ----------


def test_local_action_has_nine_residual_blocks_and_a_pool_after_every_two() -> None:
    net = LocalAction(LocalActionConfig())  # the paper's defaults
    stem = list(net.stem)
    assert isinstance(stem[0], nn.Conv2d) and isinstance(stem[1], nn.ReLU) and len(stem) == 2
    assert stem[0].kernel_size == (3, 3) and stem[0].out_channels == 32 and stem[0].in_channels == 6
    pattern = "".join(
        "R" if isinstance(m, ResidualBlock) else "P" if isinstance(m, nn.MaxPool2d) else "?" for m in net.body
    )
    assert pattern == "RRPRRPRRPRRPR"
    assert sum(isinstance(m, ResidualBlock) for m in net.modules()) == 9
    assert all(m.stride == 2 for m in net.body if isinstance(m, nn.MaxPool2d))
    assert all(
        b.conv1.in_channels == b.conv2.out_channels == 32 for b in net.body if isinstance(b, ResidualBlock)
    )


def test_residual_block_adds_its_input() -> None:
    block = ResidualBlock(4, 3)
    for conv in (block.conv1, block.conv2):
        nn.init.zeros_(conv.weight)
        nn.init.zeros_(conv.bias)
    x = torch.randn(2, 4, 8, 8)
    assert torch.equal(block(x), torch.relu(x))


def test_local_action_rejects_a_fovea_the_pools_cannot_halve() -> None:
    with pytest.raises(ConfigError, match="divisible"):
        LocalActionConfig(fovea_size=24)


# -- gaze MDN ------------------------------------------------------------------------------------------------


def log_normal_diag(x: list[float], mu: list[float], sd: list[float]) -> float:
    return sum(
        -0.5 * math.log(2 * math.pi) - math.log(s) - 0.5 * ((a - m) / s) ** 2
        for a, m, s in zip(x, mu, sd, strict=True)
    )


def test_mixture_log_prob_equals_hand_computed_log_sum_exp() -> None:
    """Known weights, means and diagonal scales: -log Σ_i p_i N(g; μ_i, Σ_i) by hand (the paper's Eq. 4)."""
    weights = [0.5, 0.3, 0.2]
    means = [[0.0, 0.0, 0.1, 0.0], [0.5, -0.5, 0.4, -0.5], [-0.3, 0.2, -0.4, 0.2]]
    sds = [[0.1, 0.2, 0.1, 0.2], [0.3, 0.3, 0.3, 0.3], [0.05, 0.1, 0.2, 0.4]]
    g = [0.1, -0.1, 0.15, 0.05]
    terms = [math.log(w) + log_normal_diag(g, m, s) for w, m, s in zip(weights, means, sds, strict=True)]
    top = max(terms)
    expected_nll = -(top + math.log(sum(math.exp(t - top) for t in terms)))

    logits = torch.log(torch.tensor([weights]))
    scale_tril = torch.diag_embed(torch.tensor([sds]))
    mix = GazeMDN.mixture(logits, torch.tensor([means]), scale_tril)
    assert -mix.log_prob(torch.tensor([g])).item() == pytest.approx(expected_nll, rel=1e-5)


def test_mdn_nll_equals_log_sum_exp_of_its_full_covariance_gaussians() -> None:
    torch.manual_seed(0)
    cfg = GazeMDNConfig(
        image_size=32, conv_channels=(4, 4, 4, 4, 4), conv_strides=(2, 1, 1, 1, 1), mlp_hidden=16
    )
    net = GazeMDN(cfg)
    batch = fake_batch(32, 16, 8)
    logits, means, tril = net.params(batch[K.GLOBAL_VIEW])
    assert logits.shape == (B, 8) and means.shape == (B, 8, 4) and tril.shape == (B, 8, 4, 4)
    assert torch.equal(tril, torch.tril(tril)) and (torch.diagonal(tril, dim1=-2, dim2=-1) > 0).all()
    g = batch[K.GAZE].flatten(1).double()  # (B, 4)
    cov = (tril @ tril.transpose(-1, -2)).double()  # (B, K, 4, 4)
    diff = g[:, None, :] - means.double()  # (B, K, 4)
    maha = torch.einsum("bki,bkij,bkj->bk", diff, torch.linalg.inv(cov), diff)
    log_n = -0.5 * (4 * math.log(2 * math.pi) + torch.logdet(cov) + maha)
    expected = -torch.logsumexp(torch.log_softmax(logits.double(), -1) + log_n, dim=-1)
    assert torch.allclose(net.nll(batch).double(), expected, rtol=1e-4, atol=1e-4)
    loss, metrics = net.loss(batch)
    assert loss.item() == pytest.approx(expected.mean().item(), rel=1e-4)
    assert set(metrics) == {"nll", "err_px"}
    best = means[torch.arange(B), logits.argmax(-1)].clamp(-1, 1).reshape(B, 2, 2)
    err = ((best - batch[K.GAZE]).norm(dim=-1) * 128).mean()  # px of a 256² view
    assert metrics["err_px"].item() == pytest.approx(err.item(), rel=1e-5)


def test_mdn_mean_term_adds_the_weighted_squared_error_of_the_mixture_mean() -> None:
    cfg = GazeMDNConfig(image_size=32, conv_channels=(4,) * 5, conv_strides=(2, 1, 1, 1, 1), mlp_hidden=16)
    batch = fake_batch(32, 16, 8)
    torch.manual_seed(0)
    plain = GazeMDN(cfg)
    torch.manual_seed(0)
    weighted = GazeMDN(dataclasses.replace(cfg, mean_weight=50.0))
    logits, means, _ = weighted.params(batch[K.GLOBAL_VIEW])
    mixture_mean = (torch.softmax(logits, -1)[..., None] * means).sum(1)  # (B, 4)
    mse = ((mixture_mean - batch[K.GAZE].flatten(1)) ** 2).sum(-1).mean()
    nll, _ = plain.loss(batch)
    loss, metrics = weighted.loss(batch)
    assert set(metrics) == {"nll", "err_px", "mean_sq_err"} and metrics["nll"].item() == pytest.approx(
        nll.item()
    )
    assert metrics["mean_sq_err"].item() == pytest.approx(mse.item(), rel=1e-5)
    assert loss.item() == pytest.approx(nll.item() + 50.0 * mse.item(), rel=1e-5)
    with pytest.raises(ConfigError):
        GazeMDNConfig(mean_weight=-1.0)


def test_the_mean_term_teaches_the_mdn_a_coupled_coordinate_the_nll_alone_leaves_at_the_mean() -> None:
    """Stereo-coupled targets (both eyes' y equal, x a disparity apart) read off a bright pixel: after the
    same 150 steps the mean term's net is within ~0.5 px of 16, the NLL's alone several px off (seeded)."""
    gen = torch.Generator().manual_seed(1)
    n, size = 256, 16
    px = torch.randint(2, size - 2, (n, 2), generator=gen)
    views = torch.zeros(n, 2, 3, size, size)
    views[torch.arange(n), :, :, px[:, 1], px[:, 0]] = 1.0
    centre = (2 * (px.float() + 0.5) / size - 1)[:, None, :].expand(n, 2, 2).clone()
    centre[:, 1, 0] -= 0.1  # disparity
    batch = {K.GLOBAL_VIEW: views, K.GAZE: centre}
    cfg = GazeMDNConfig(image_size=size, conv_channels=(8,) * 5, conv_strides=(1,) * 5, mlp_hidden=32)

    def y_error(mean_weight: float) -> float:
        torch.manual_seed(0)
        net = GazeMDN(dataclasses.replace(cfg, mean_weight=mean_weight))
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(150):
            opt.zero_grad()
            net.loss(batch)[0].backward()
            opt.step()
        return (net.predict(views)[..., 1] - centre[..., 1]).abs().mean().item()

    weighted, plain = y_error(100.0), y_error(0.0)
    assert weighted < 0.15 and weighted < 0.5 * plain  # measured: 0.07 and 0.26 (normalised units)


def test_mdn_predict_is_the_most_weighted_components_mean() -> None:
    torch.manual_seed(0)
    net = GazeMDN(
        GazeMDNConfig(image_size=32, conv_channels=(4,) * 5, conv_strides=(2, 1, 1, 1, 1), mlp_hidden=16)
    )
    view = fake_batch(32, 16, 8)[K.GLOBAL_VIEW]
    logits, means, _ = net.params(view)
    best = logits.argmax(-1)
    expected = means[torch.arange(B), best].reshape(B, 2, 2).clamp(-1, 1)
    assert torch.allclose(net.predict(view), expected)


# -- spatial softmax and foveation -------------------------------------------------------------------------


def test_spatial_softmax_finds_a_peak_at_its_pixel_centre() -> None:
    ss = SpatialSoftmax(SpatialSoftmaxConfig(height=8, width=16, initial_temperature=0.01))
    features = torch.zeros(1, 2, 8, 16)
    features[0, 0, 2, 5] = 1.0  # row 2, column 5
    features[0, 1, 7, 0] = 1.0
    kp = ss(features)
    assert kp.shape == (1, 2, 2)
    assert kp[0, 0].tolist() == pytest.approx([(2 * 5 + 1) / 16 - 1, (2 * 2 + 1) / 8 - 1], abs=1e-3)
    assert kp[0, 1].tolist() == pytest.approx([1 / 16 - 1, 15 / 8 - 1], abs=1e-3)


def test_fovea_is_centred_on_the_gaze_and_the_marker_lands_in_its_centre() -> None:
    view = torch.zeros(2, 2, 3, 64, 64)
    # sample 0: markers at (x=40, y=20) left and (x=30, y=20) right; sample 1: one marker at (10, 50)
    view[0, 0, :, 20, 40] = 1.0
    view[0, 1, :, 20, 30] = 1.0
    view[1, :, 1, 50, 10] = 1.0
    centre_px = torch.tensor([[[40.5, 20.5], [30.5, 20.5]], [[10.5, 50.5], [10.5, 50.5]]])
    gaze = normalised_from_px(centre_px, 64)
    fovea = foveate(view, gaze, 16)
    assert fovea.shape == (2, 2, 3, 16, 16)
    # crop origin = floor(gaze) - 8 → the gazed-at pixel sits at index 8 of the crop (the centre of 16 px)
    assert fovea[0, 0, :, 8, 8].tolist() == [1.0, 1.0, 1.0] and fovea[0, 0].sum() == 3
    assert fovea[0, 1, :, 8, 8].tolist() == [1.0, 1.0, 1.0] and fovea[0, 1].sum() == 3
    assert fovea[1, 0, 1, 8, 8] == 1.0 and fovea[1, 1, 1, 8, 8] == 1.0


def test_fovea_is_the_global_views_pixels_exactly() -> None:
    view = torch.rand(1, 2, 3, 32, 32)
    gaze = normalised_from_px(torch.tensor([[[12.0, 20.0], [16.9, 16.2]]]), 32)
    fovea = foveate(view, gaze, 16)
    assert torch.equal(fovea[0, 0], view[0, 0, :, 12:28, 4:20])  # origin (x0, y0) = (4, 12)
    assert torch.equal(fovea[0, 1], view[0, 1, :, 8:24, 8:24])


def test_fovea_clamps_at_the_borders() -> None:
    view = torch.arange(64 * 64, dtype=torch.float32).reshape(1, 1, 1, 64, 64).expand(1, 2, 1, 64, 64)
    gaze = torch.tensor([[[-1.0, -1.0], [1.0, 1.0]]])  # top-left corner, bottom-right corner
    assert crop_origin_px(gaze, (64, 64), 16).tolist() == [[[0, 0], [48, 48]]]
    fovea = foveate(view, gaze, 16)
    assert torch.equal(fovea[0, 0, 0], view[0, 0, 0, :16, :16])
    assert torch.equal(fovea[0, 1, 0], view[0, 1, 0, 48:, 48:])
    far = foveate(view, torch.tensor([[[5.0, -7.0], [0.0, 0.0]]]), 16)  # way outside: still a valid crop
    assert torch.equal(far[0, 0, 0], view[0, 0, 0, :16, 48:])


def test_the_global_view_is_the_block_mean_of_a_sharper_view() -> None:
    view = torch.rand(3, 2, 3, 16, 16)
    small = global_from_view(view, 4)
    assert small.shape == (3, 2, 3, 4, 4)
    assert torch.allclose(small[1, 0, 2, 1, 3], view[1, 0, 2, 4:8, 12:16].mean())
    assert global_from_view(view, 16) is view  # same size: the view itself
    with pytest.raises(ValueError, match="integer factor"):
        global_from_view(view, 6)


def test_foveate_keeps_uint8_views() -> None:
    view = torch.randint(0, 255, (1, 2, 3, 32, 32), dtype=torch.uint8)
    assert foveate(view, torch.zeros(1, 2, 2), 16).dtype == torch.uint8


# -- force net --------------------------------------------------------------------------------


def test_force_net_attention_maps_and_rollout() -> None:
    torch.manual_seed(0)
    tcfg = WrenchTransformerConfig(window=8, d_model=16, heads=2, layers=3, ff_dim=32)
    net = ForceNet(ForceNetConfig(fovea_size=16, conv_channels=(4,), transformer=tcfg, mlp_hidden=16))
    wrench = torch.randn(B, 8, 12)
    maps = net.attention_maps(wrench)
    assert len(maps) == 3 and all(m.shape == (B, 2, 12, 12) for m in maps)
    assert all(torch.allclose(m.sum(-1), torch.ones(B, 2, 12)) for m in maps)
    rollout = net.attention_rollout(wrench)
    assert rollout.shape == (B, 12, 12) and (rollout >= 0).all()
    assert torch.allclose(rollout.sum(-1), torch.ones(B, 12), atol=1e-5)
    # attention that only looks at itself rolls out to the identity
    eye = torch.eye(12).expand(B, 2, 12, 12)
    assert torch.allclose(attention_rollout([eye, eye]), torch.eye(12).expand(B, 12, 12))


def test_force_net_uses_the_wrench() -> None:
    torch.manual_seed(0)
    p = get_profile("smoke")
    net = ForceNet(p.network_config("force_net")).eval()
    b = fake_batch(p.global_size, p.fovea_size, p.wrench_rows)
    other = b[K.WRENCH] + 1.0
    state = b[K.STATE]
    assert not torch.allclose(net(b[K.FOVEA], b[K.WRENCH], state), net(b[K.FOVEA], other, state))
    with pytest.raises(ValueError, match="wrench"):
        net(b[K.FOVEA], b[K.WRENCH][:, :-1], state)


def test_a_force_net_with_gripper_input_reads_the_state_s_gripper_only() -> None:
    torch.manual_seed(0)
    p = get_profile("smoke")
    net = ForceNet(p.network_config("force_net")).eval()
    assert p.force_gripper  # the smoke profile's, as the cpu profile's
    plain = ForceNet(dataclasses.replace(p, force_gripper=False).network_config("force_net"))
    assert plain.reads == ForceNet.reads
    assert K.STATE in net.reads and K.STATE not in ForceNet.reads  # the paper's reads no state
    b = fake_batch(p.global_size, p.fovea_size, p.wrench_rows)
    out = net(b[K.FOVEA], b[K.WRENCH], b[K.STATE])
    moved = b[K.STATE].clone()
    moved[:, :9] += 1.0  # pose features: not read
    assert torch.equal(net(b[K.FOVEA], b[K.WRENCH], moved), out)
    moved[:, 9] += 1.0  # the gripper
    assert not torch.allclose(net(b[K.FOVEA], b[K.WRENCH], moved), out)
    with pytest.raises(ValueError, match="gripper"):
        net(b[K.FOVEA], b[K.WRENCH])
    assert torch.isfinite(net.loss(b)[0])


def _tiny_force_net(components: int) -> ForceNet:
    tcfg = WrenchTransformerConfig(window=4, d_model=8, heads=2, layers=1, ff_dim=16)
    return ForceNet(
        ForceNetConfig(
            fovea_size=8, conv_channels=(4,), transformer=tcfg, mlp_hidden=32, action_components=components
        )
    )


@pytest.mark.parametrize("kind", ["global_action", "local_action", "force_net", "no_gaze"])
def test_a_mixture_action_net_acts_on_its_most_weighted_component(kind: str) -> None:
    torch.manual_seed(0)
    p = dataclasses.replace(get_profile("smoke"), action_components=(("GraspCap", 3),))
    assert p.network_config(kind, subtask="GraspBottle").action_components == 0  # the paper's elsewhere
    cfg = p.network_config(kind, with_wrench=True, subtask="GraspCap")
    net = build_network(kind, network_record(build_network(kind, cfg))["config"]).eval()
    assert net.config.action_components == 3
    b = fake_batch(p.global_size, p.fovea_size, p.wrench_rows)
    action = predict_action(net, b)
    loss, parts = net.loss(b)
    assert action.shape == (B, 7) and set(parts) == {"nll", "mse"} and torch.isfinite(loss)
    assert torch.allclose(parts["mse"], F.mse_loss(action, b[K.ACTION]))
    with pytest.raises(ConfigError, match="action_components"):
        type(cfg)(action_components=-1)


def test_the_mixture_acts_on_the_mean_of_its_most_weighted_component_and_is_fitted_by_its_nll() -> None:
    torch.manual_seed(0)
    cfg = ForceNetConfig(action_components=4)
    raw = torch.randn(B, action_mixture.output_dim(cfg))
    assert raw.shape[1] == 4 * (1 + 2 * 7)
    mixture = action_mixture.mixture(raw, cfg)
    assert mixture.batch_shape == (B,) and mixture.event_shape == (7,)
    best = mixture.mixture_distribution.logits.argmax(-1)
    means = mixture.component_distribution.mean  # (B, K, 7)
    assert torch.equal(action_mixture.act(raw, cfg), means[torch.arange(B), best])
    target = torch.randn(B, 7)
    loss, parts = action_mixture.loss(raw, target, cfg)
    assert torch.allclose(loss, -mixture.log_prob(target).mean()) and set(parts) == {"nll", "mse"}
    plain, one = ForceNetConfig(), raw[:, :7]  # the paper's: the head's output is the action
    assert action_mixture.output_dim(plain) == 7 and torch.equal(action_mixture.act(one, plain), one)
    assert torch.allclose(action_mixture.loss(one, target, plain)[0], F.mse_loss(one, target))


def test_a_mixture_keeps_two_demonstrated_choices_apart_where_a_regression_averages_them() -> None:
    """The same observation, two demonstrated actions (turn on squeezing, or open without turning): the
    regression learns their average (turn while opening), the mixture one of the two."""
    b = fake_batch(16, 8, 4, b=64)
    for key in (K.FOVEA, K.WRENCH):
        b[key] = b[key][:1].expand_as(b[key]).contiguous()
    turn, release = torch.zeros(7), torch.zeros(7)
    turn[5], turn[6], release[6] = 1.0, -1.0, 1.0  # yaw, gripper
    b[K.ACTION] = torch.stack([turn if i % 2 else release for i in range(64)])
    out = {}
    for components in (0, 2):
        torch.manual_seed(0)  # a mixture can also settle in one broad component: a fixed start
        net = _tiny_force_net(components)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(300):
            opt.zero_grad()
            net.loss(b)[0].backward()
            opt.step()
        out[components] = net.eval()(b[K.FOVEA][:1], b[K.WRENCH][:1])[0].detach()
    assert torch.allclose(out[0], (turn + release) / 2, atol=0.1)
    assert min((out[2] - turn).abs().max(), (out[2] - release).abs().max()) < 0.1


def test_no_gaze_with_force_needs_the_wrench() -> None:
    p = get_profile("smoke")
    net = NoGaze(p.network_config("no_gaze", with_wrench=True))
    b = fake_batch(p.global_size, p.fovea_size, p.wrench_rows)
    assert net(b[K.GLOBAL_VIEW], b[K.STATE], b[K.WRENCH]).shape == (B, 7)
    with pytest.raises(ValueError, match="wrench"):
        net(b[K.GLOBAL_VIEW], b[K.STATE])
    plain = NoGaze(NoGazeConfig(image_size=32, conv_channels=(4,) * 5, mlp_hidden=16))
    assert plain.transformer is None and len(plain.encoder.convs) == 10  # five conv + ReLU pairs


def test_classifier_accuracy_metric() -> None:
    net = Classifier(ClassifierConfig(fovea_size=16, conv_channels=(4,), mlp_hidden=8))
    b = fake_batch(32, 16, 8)
    _, metrics = net.loss(b)
    assert 0.0 <= float(metrics["accuracy"]) <= 1.0


# -- policy spec and profiles ----------------------------------------------------------------------


def test_policy_spec_table() -> None:
    routes = {(s, a): subtask_spec(s, a).route for s in SUBTASKS for a in ABLATIONS}
    assert routes[("GraspBottle", "none")] == "global"
    assert routes[("GraspCap", "none")] == "dual"
    assert routes[("Rotate", "none")] == "force"
    assert routes[("Rotate", "no-force")] == "global"
    assert routes[("GraspCap", "no-da")] == "global" and routes[("Rotate", "no-da")] == "force"
    assert {routes[(s, "no-gaze")] for s in SUBTASKS} == {"no_gaze"}
    cap = subtask_spec("GraspCap")
    assert set(cap.roles) == {"gaze", "classifier", "global", "local"}
    assert (cap.training_steps("global"), cap.training_steps("local"), cap.training_steps("gaze")) == (
        "global",
        "local",
        "all",
    )
    assert subtask_spec("GraspBottle").arm == "right" and subtask_spec("Rotate").arm == "left"
    assert (
        subtask_spec("Rotate", "no-gaze").uses_wrench and not subtask_spec("Rotate", "no-force").uses_wrench
    )
    with pytest.raises(ConfigError):
        subtask_spec("Pour")
