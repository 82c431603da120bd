"""Training profiles: image sizes, network widths and optimiser settings, one named set each.

    paper  the paper's setup (256² global view, 128² fovea, 300 epochs, RAdam lr 3e-5, weight decay 0.01);
           for GPUs. The paper gives no batch size; 64 per process is ours.
    cpu    64² global / 32² fovea (GraspCap's: 64² of a 128² view, `subtask_views`), narrower CNNs, 20
           epochs, for a full policy (all subtasks) in under an hour on 2 CPU cores for ~2·10⁴ steps
           (one-thread training rates measured on the loaded shared machine: gaze MDN 550-750, global
           600-1300, local 260-400, force 900-1400, classifier 2000-4000 samples/s: ~25 min with 32²
           foveae everywhere; GraspCap's nets at 64² foveae: local 66, global 220, classifier 400
           samples/s, ~18 min more per candidate). lr 1e-3: at the paper's 3e-5 twenty epochs barely learn.
    smoke  32² / 16², tiny widths, 2 epochs: the whole pipeline in about a minute, for tests.

Two image sizes: `view_size`, the camera view the foveae are cropped from (decoded once, cached), and
`global_size`, what the networks that see the whole view get (the view area-averaged down by an integer
factor). In the paper both are 256 and the fovea is half of it (128), as in every profile here; a profile
may cut its foveae from a sharper view than its global one (at the cpu profile's 64² a pixel is 4.6 mm of
the scene at the cap, 0.74 m from the eyes).

Every profile leaves the demonstrator's waits out, trains the nets that read the state on noisy states
with corrective targets, and trains the gaze MDN on views with random rectangles painted over them, so that
it finds the target and not the (human) hands (trainer.dataset.augment; ours, not the paper's). The cpu
profile paints both arms out of GraspCap's and Rotate's views by their kinematics, in training and on the
robot alike (trainer.dataset.arm_mask; ours), which closes the visual gap there, and its Rotate net
predicts a mixture over the action instead of one action (`action_components`,
trainer.networks.action_mixture; ours): a regression averaged "turn on" and "let go" into a slip. A
profile may also have a subtask's nets predict the gripper's opening to command instead of its Δ
(`gripper_targets`), or the offset to the subtask's last pose, or to the pose `goal_horizon_s` ahead,
instead of the pose's Δ (`pose_targets`, followed at most `goal_step_m` a step); both trainer.action_target,
ours, measured in docs/evaluation.md: the cpu profile's Rotate nets predict the opening (the fingers
slipped on the cap with the Δ), no profile uses pose targets. The cpu and smoke
profiles also train the gaze MDN with a squared-error term on its mean beside the NLL
(`gaze_mean_weight`, GazeMDNConfig.mean_weight: with the NLL alone its y stayed at the data's mean).
A profile may train a subtask's networks K times from K seeds and have the robot act on the mean of the
K chains' actions (`ensemble`, trainer.pipeline and trainer.policy; ours; none does: measured in
docs/evaluation.md).
A profile may give a subtask its own view and fovea sizes (`subtask_views`; ours): its foveae are cut from
a sharper view than the others' while its global view stays global_size; the version records them per
subtask and the robot decodes that subtask's views at its size (trainer.policy).
`network_config(kind)` turns a profile into a network's config dataclass.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from services.common.errors import ConfigError
from services.common.task import SUBTASKS
from trainer.action_target import DEFAULT_GOAL_STEP_M, ActionTarget
from trainer.dataset.arm_mask import ArmMask
from trainer.dataset.augment import GazeViews, IdleSteps, StateNoise
from trainer.networks.classifier import ClassifierConfig
from trainer.networks.force_net import ForceNetConfig, WrenchTransformerConfig
from trainer.networks.gaze_mdn import GazeMDNConfig
from trainer.networks.global_action import GlobalActionConfig
from trainer.networks.local_action import LocalActionConfig
from trainer.networks.no_gaze import NoGazeConfig


@dataclass(frozen=True)
class Profile:
    name: str
    global_size: int  # px, square: the networks that see the whole view (gaze MDN, no-gaze baseline)
    fovea_size: int  # px, square: the crop around the gaze
    view_size: int  # px, square: the view foveae are cropped from; a multiple of global_size
    epochs: int
    lr: float
    weight_decay: float
    batch_size: int  # per process
    gaze_channels: tuple[int, ...]  # the gaze MDN's (and no-gaze baseline's) five convs
    gaze_strides: tuple[int, ...]
    action_channels: tuple[int, ...]  # the global-action CNN (also the force net's)
    classifier_channels: tuple[int, ...]
    local_channels: int
    mlp_hidden: int
    wrench_window: int  # raw F/T samples per window
    transformer_d_model: int
    transformer_heads: int
    transformer_layers: int
    transformer_ff_dim: int
    gaze_components: int = 8
    gaze_mean_weight: float = 0.0  # ours: GazeMDNConfig.mean_weight (0: the paper's NLL alone)
    val_fraction: float = 0.1  # by episode (paper: 90/10)
    # closed-loop robustness, ours (trainer.dataset.augment): waits left out, state noise with
    # corrective targets for the networks that read the state
    idle: IdleSteps = field(default_factory=IdleSteps)
    state_noise: StateNoise = field(default_factory=StateNoise)
    gaze_views: GazeViews = field(default_factory=GazeViews)  # the gaze MDN's training views
    # ours: mean F/T of each of the last N control periods before the raw window (trainer.dataset.steps),
    # so the force net can tell a stroke's start from its end and a regrasp from a stroke
    wrench_history: int = 0
    force_gripper: bool = False  # ours: the force net also reads the gripper command (ForceNetConfig)
    # ours: (subtask, K) pairs: that subtask's action nets predict a K-component mixture over the action
    # (trainer.networks.action_mixture); the others, and every subtask by default, the paper's one action
    action_components: tuple[tuple[str, int], ...] = ()
    # ours: the subtasks whose action nets predict the gripper's next opening instead of its Δ
    # (trainer.action_target); none by default (the paper's Δ)
    gripper_targets: tuple[str, ...] = ()
    # ours: the subtasks whose action nets predict the offset to the subtask's last pose instead of the
    # pose's Δ, which the robot follows at most goal_step_m per step (trainer.action_target); none by default
    pose_targets: tuple[str, ...] = ()
    goal_step_m: float = DEFAULT_GOAL_STEP_M
    goal_horizon_s: float | None = None  # the goal: the pose this far ahead, or at the subtask's end
    # ours: (subtask, K) pairs: that subtask's networks are trained K times on the same data from K seeds,
    # and the robot acts on the mean of the K members' actions (trainer.policy); one set by default
    ensemble: tuple[tuple[str, int], ...] = ()
    # ours: the subtasks whose views have both arms painted out by their kinematics, in training and on the
    # robot alike (trainer.dataset.arm_mask); none by default
    arm_mask: ArmMask = field(default_factory=ArmMask)
    # ours: (subtask, view_size, fovea_size): that subtask's foveae are cut at these sizes instead of the
    # profile's (its global view stays global_size; overriding view_size/fovea_size leaves it); none by
    # default
    subtask_views: tuple[tuple[str, int, int], ...] = ()

    def __post_init__(self) -> None:
        if self.view_size % self.global_size or not self.fovea_size <= self.view_size:
            raise ConfigError(
                f"profile {self.name!r}: view {self.view_size} px must be a multiple of the global view's "
                f"{self.global_size} px and hold the {self.fovea_size} px fovea"
            )
        for subtask, k in self.ensemble:
            if k < 1:
                raise ConfigError(f"profile {self.name!r}: {subtask}'s ensemble needs a member, got {k}")
        named = [subtask for subtask, *_ in self.subtask_views]
        if len(set(named)) != len(named):
            raise ConfigError(f"profile {self.name!r}: subtask_views names a subtask twice: {named}")
        for subtask, *_ in self.subtask_views:
            if subtask not in SUBTASKS:
                raise ConfigError(f"profile {self.name!r}: subtask_views names unknown subtask {subtask!r}")
            self.for_subtask(subtask)  # checks its sizes as a profile's

    def for_subtask(self, subtask: str | None) -> Profile:
        """This profile at `subtask`'s image sizes (subtask_views), itself where it has none."""
        sizes = {s: (v, f) for s, v, f in self.subtask_views}
        if subtask not in sizes:
            return self
        view, fovea = sizes[subtask]
        try:
            return replace(self, view_size=view, fovea_size=fovea, subtask_views=())
        except ConfigError as e:
            raise ConfigError(f"{e} (its {subtask} views)") from None

    def components(self, subtask: str | None) -> int:
        """How many mixture components `subtask`'s action nets predict (0: one action)."""
        return dict(self.action_components).get(subtask, 0) if subtask else 0

    def members(self, subtask: str) -> int:
        """How many times `subtask`'s networks are trained (an ensemble's members; 1: no ensemble)."""
        return dict(self.ensemble).get(subtask, 1)

    def action_target(self, subtask: str) -> ActionTarget:
        """What `subtask`'s action nets predict (trainer.action_target)."""
        return ActionTarget(
            "target" if subtask in self.gripper_targets else "delta",
            "goal" if subtask in self.pose_targets else "delta",
            self.goal_step_m,
            self.goal_horizon_s,
        )

    def network_config(self, kind: str, *, with_wrench: bool = False, subtask: str | None = None):
        """The config of network `kind` at this profile's sizes (`with_wrench`: no_gaze for Rotate), for
        `subtask`'s nets where the profile treats subtasks differently (action_components, subtask_views)."""
        scoped = self.for_subtask(subtask)
        if scoped is not self:
            return scoped.network_config(kind, with_wrench=with_wrench, subtask=subtask)
        if kind == "gaze_mdn":
            return GazeMDNConfig(
                image_size=self.global_size,
                conv_channels=self.gaze_channels,
                conv_strides=self.gaze_strides,
                mlp_hidden=self.mlp_hidden,
                components=self.gaze_components,
                mean_weight=self.gaze_mean_weight,
            )
        if kind == "global_action":
            return GlobalActionConfig(
                fovea_size=self.fovea_size,
                conv_channels=self.action_channels,
                mlp_hidden=self.mlp_hidden,
                action_components=self.components(subtask),
            )
        if kind == "local_action":
            return LocalActionConfig(
                fovea_size=self.fovea_size,
                channels=self.local_channels,
                mlp_hidden=self.mlp_hidden,
                action_components=self.components(subtask),
            )
        if kind == "classifier":
            return ClassifierConfig(
                fovea_size=self.fovea_size, conv_channels=self.classifier_channels, mlp_hidden=self.mlp_hidden
            )
        if kind == "force_net":
            return ForceNetConfig(
                fovea_size=self.fovea_size,
                conv_channels=self.action_channels,
                transformer=self.transformer_config(),
                mlp_hidden=self.mlp_hidden,
                gripper_input=self.force_gripper,
                action_components=self.components(subtask),
            )
        if kind == "no_gaze":
            return NoGazeConfig(
                image_size=self.global_size,
                conv_channels=self.gaze_channels,
                conv_strides=self.gaze_strides,
                force=self.transformer_config() if with_wrench else None,
                mlp_hidden=self.mlp_hidden,
                action_components=self.components(subtask),
            )
        raise ConfigError(f"unknown network kind {kind!r}")

    @property
    def wrench_rows(self) -> int:
        """Rows of the F/T input: the history's, then the raw window's."""
        return self.wrench_history + self.wrench_window

    def transformer_config(self) -> WrenchTransformerConfig:
        return WrenchTransformerConfig(
            window=self.wrench_rows,
            d_model=self.transformer_d_model,
            heads=self.transformer_heads,
            layers=self.transformer_layers,
            ff_dim=self.transformer_ff_dim,
        )


PROFILES: dict[str, Profile] = {
    "paper": Profile(
        name="paper",
        global_size=256,
        fovea_size=128,
        view_size=256,
        epochs=300,
        lr=3e-5,
        weight_decay=0.01,
        batch_size=64,
        gaze_channels=(32, 32, 64, 64, 64),
        gaze_strides=(2, 1, 2, 1, 1),  # SpatialSoftmax over 64×64
        action_channels=(32, 64, 128, 128, 256),  # 128 → 4×4×256
        classifier_channels=(16, 32, 64, 64),
        local_channels=32,
        mlp_hidden=200,
        wrench_window=32,
        transformer_d_model=64,
        transformer_heads=4,
        transformer_layers=2,
        transformer_ff_dim=128,
    ),
    "cpu": Profile(
        name="cpu",
        global_size=64,
        fovea_size=32,
        view_size=64,
        epochs=20,
        lr=1e-3,
        weight_decay=0.01,
        batch_size=32,
        gaze_channels=(16, 16, 32, 32, 32),
        gaze_strides=(2, 2, 1, 1, 1),  # SpatialSoftmax over 16×16
        # the gaze MDNs' mean term (GazeMDNConfig.mean_weight), 120 demonstrations: master validation error
        # (median, px at 256²) GraspBottle 9.8 → 5.1, GraspCap 15.9 → 6.2 (with its painted views); GraspCap
        # in the twin from the demonstration's hand-over, 12 trials: 3 → 7 with the MDN trained alone
        # (100: 6, 10⁴: 7), 4 with the whole-policy run v0036 (docs/evaluation.md: the spread between runs)
        gaze_mean_weight=1000.0,
        action_channels=(16, 32, 32, 64),  # 32 → 2×2×64
        classifier_channels=(8, 16, 32),
        local_channels=16,
        mlp_hidden=200,
        wrench_window=16,
        # Rotate from the demonstration's hand-over (`m2r eval --from Rotate`, docs/evaluation.md): 5/18
        # with the raw window alone, 9/18 with a 1.6 s history, 14/18 with the history and the gripper command
        wrench_history=16,
        force_gripper=True,
        # Rotate, 50 trials from the hand-over, 120 demonstrations: 18/50 with the regression, 40/50 with
        # a 5-component mixture over the action
        action_components=(("Rotate", 5),),
        # GraspCap keeps the paper's gripper Δ: from the hand-over, 50 trials, scored with the grasp's
        # height check, Δ / opening to command (trainer.action_target) on the same split: 8/17 (120
        # demonstrations), 10/10 (120, --seed 1), 22/8 (240): the spread between runs, not the target.
        # Rotate's force net predicts the opening to command: from the hand-over (`m2r eval --from
        # Rotate`), the wide-open recording, Δ against opening: 35/46 against 46/46 (split of seed 1),
        # 11/50 against 44/50 (seed 0); with the Δ the fingers slipped round the cap while the net
        # deepened its squeeze a step at a time
        gripper_targets=("Rotate",),
        # GraspCap from the demonstration's hand-over, 50 trials, 120 demonstrations, the same split:
        # 9/50 on plain views, 30/50 with the arms painted out (trainer.dataset.arm_mask; both scored before
        # the height check). GraspBottle (`--until GraspBottle`) stays plain: 49/50 plain, 30/50 masked
        # (the right gripper's top is painted over as it reaches the bottle)
        arm_mask=ArmMask(subtasks=("GraspCap", "Rotate")),
        # GraspCap's foveae: 64² of a 128² view (2.3 mm a pixel at the cap, not 4.6), GraspBottle and Rotate
        # keep 32² of 64². The whole task, 50 trials from the validation starts (split of seed 0, 3 GraspCap
        # candidates, docs/evaluation.md): 98 / 94 / 90 % against 98 / 78 / 72 % with 32² GraspCap foveae (10
        # candidates); every subtask at 64² of 128²: 54 / 48 / 44 % (GraspBottle tilted the bottle)
        subtask_views=(("GraspCap", 128, 64),),
        transformer_d_model=32,
        transformer_heads=4,
        transformer_layers=2,
        transformer_ff_dim=64,
    ),
    "smoke": Profile(
        name="smoke",
        global_size=32,
        fovea_size=16,
        view_size=32,
        epochs=2,
        lr=1e-3,
        weight_decay=0.01,
        batch_size=16,
        gaze_channels=(4, 4, 8, 8, 8),
        gaze_strides=(2, 1, 1, 1, 1),
        gaze_mean_weight=1000.0,
        action_channels=(4, 8),
        classifier_channels=(4, 8),
        local_channels=4,
        mlp_hidden=32,
        wrench_window=8,
        wrench_history=2,
        force_gripper=True,
        action_components=(("Rotate", 2),),
        transformer_d_model=16,
        transformer_heads=2,
        transformer_layers=1,
        transformer_ff_dim=32,
    ),
}


def get_profile(name: str, **overrides) -> Profile:
    """The named profile, with fields replaced by `overrides` (e.g. epochs=5)."""
    if name not in PROFILES:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return replace(PROFILES[name], **overrides) if overrides else PROFILES[name]
