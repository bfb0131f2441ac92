"""The planner's configuration: one frozen dataclass for the whole CdDrive network (and the ego-status MLP).

Every size, switch and constant of the model lives here with its unit; `presets.py` fills it for the paper
and for the small CPU model. Paper values (shared/paper/cddrive.tex, Table "Additional hyperparameters and
weights", section 4) are marked [paper]; the open decisions of shared/spec/models.md section 5.4 are marked
with their number (D1 ... D19) and say which reading we take.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..core.errors import ConfigError
from ..pdm.config import TARGET_SUBSCORES

MODEL_KINDS = ("cddrive", "ego_status_mlp", "transfuser")
CANDIDATE_SETS = ("vocab", "refined", "unified")
REFINERS = ("diffusion", "regression")
DECISION_RULES = ("sum_log", "log_weighted_sum", "linear")
WTA_WINNERS = ("refined", "anchor")
IMITATION_OVER = ("candidates", "vocab")


@dataclass(frozen=True)
class PlannerConfig:
    """Model configuration.

    Perception (TransFuser, NAVSIM's transfuser_config.py):
        use_camera: False = the LiDAR-only variant (no image branch; data without cameras).
        resnet_layers: BasicBlocks per stage (ResNet-34: 3, 4, 6, 3). resnet_width: stem width (64).
        camera_hw: expected camera input (256, 1024); camera_scale / lidar_scale: input down-sampling
            factors applied inside the model (1 = NAVSIM's resolution).
        gpt_layers, gpt_heads, gpt_dropout: each of the 4 fusion transformers; img_anchors (8, 32) and
            lidar_anchors (8, 8) are their token grids.
        bev_grid: side of the BEV token grid the planner uses (8 -> 64 tokens, TransFuser/WoTE).
        d_model, n_heads, d_ffn, tf_layers: the query decoder (1 ego + num_agents queries).
        fpn_channels: channels of the FPN map P3 (64).
    Refiner (DiffusionDrive's decoder, CdDrive's anchor-refinement):
        refiner: "diffusion" or "regression" (same decoder, no noise, one pass: the paper's baseline).
        diffusion_steps_train: T (1000); trunc_steps_train: t ~ U{0 .. trunc-1} in training (50, D1);
        trunc_step_infer: t_tr at test (8, D1); infer_steps: DDIM calls at test (2: t_tr, t_tr/2; D2).
        cascade_stages: decoder stages (2) [paper].
        norm_x_m, norm_y_m: the (min, max) metres mapped to [-1, 1] before noising (DiffusionDrive, D18).
        anchor_embedding: a learned per-anchor query embedding besides the noisy points (D4).
        anchor_pose_encoding: also an MLP encoding of the clean anchor's poses (n x 3, normalised), shared by
            every anchor (D4 "poses"): the query then knows its anchor exactly whatever the noise, so a
            residual that depends on the anchor is learned from every scene, not only by that anchor's rows.
        refiner_status_key: the refiner's ego cross-attention reads the ego-status token (Linear(8 -> D) of the
            status, the perception's) beside the ego query: the status predicts the residual to the nearest
            anchor linearly (benchmarks/refiner_probe.py), which a TransFuser ego query carries only in part.
        refiner_ffn_residual: a residual connection around each decoder layer's FFN (norm3(f + FFN(f))).
            DiffusionDrive's layer (and the paper preset) has none (norm3(FFN(f))); with it the refiner learns a
            status-determined residual in fewer steps (benchmarks/refiner_learnability.py), which the CPU
            recipe needs.
        bev_semantic_stride: decode the BEV maps at 1/stride of the target resolution and compare them with
            the target pixels at the centres of stride x stride blocks (1 = full 128 x 256; CPU presets use 4).
    HATNA [paper]: hatna on/off, kernel size 5, sigma (not in the paper: 1.0), alpha 1, eps 1e-6, gain.
    Candidates and scorer (WoTE):
        candidate_set: "vocab" | "refined" | "unified" (K + K) [paper: unified].
        scorer_train_vocab / scorer_train_refined: candidates of each source the scorer sees per sample in
            training (None = all K; a random subset that always holds the expert-nearest one otherwise);
            every candidate is scored at test.
        train_anchors: refine only this many anchors nearest the expert (plus the scorer's refined subset)
            in training (None = all K): the same loss while the refined winner is among them, at a fraction
            of the refiner's cost (`benchmarks/anchor_subset.py` measures how often it is).
        wm_layers, wm_ffn, traj_enc_layers: world-model and trajectory-encoder transformers (2, 512).
        metric_names: the sub-scores the sim heads predict, in the targets' order (set from the data).
        decision: "sum_log" (default, D15) | "log_weighted_sum" | "linear"; w_imitation and
            metric_weights the score weights [paper: im 0.05, NC 0.5, DAC 0.5, EP 1, TTC 1, comfort 1].
    Losses [paper]: lambda_traj 4, lambda_im 0.01, lambda_sim 0.1, lambda_lwm 0.1, lambda_bev 10,
        lambda_agent 0.1; focal alpha 0.5 / gamma 2 (WoTE) for the BEV maps; wta_winner D6.
    TransFuser (kind "transfuser"; NAVSIM's agent: the same perception, an MLP trajectory head on the ego
        query): tf_trajectory_weight 10, tf_agent_class_weight 10, tf_agent_box_weight 1, tf_bev_weight 10.
    """

    kind: str = "cddrive"
    # ---- perception
    use_camera: bool = True
    resnet_layers: tuple[int, ...] = (3, 4, 6, 3)
    resnet_width: int = 64
    camera_hw: tuple[int, ...] = (256, 1024)
    camera_scale: int = 1
    lidar_size: int = 256
    lidar_scale: int = 1
    gpt_layers: int = 2
    gpt_heads: int = 4
    gpt_dropout: float = 0.1
    img_anchors: tuple[int, ...] = (8, 32)
    lidar_anchors: tuple[int, ...] = (8, 8)
    bev_grid: int = 8
    d_model: int = 256
    n_heads: int = 8
    d_ffn: int = 1024
    tf_layers: int = 3
    fpn_channels: int = 64
    num_agents: int = 30
    num_bev_classes: int = 8
    bev_semantic_hw: tuple[int, ...] = (128, 256)
    bev_semantic_x_flip: bool = False
    bev_semantic_stride: int = 1
    # ---- trajectories
    num_poses: int = 8
    interval_s: float = 0.5
    vocab_size: int = 256
    # ---- refiner
    refiner: str = "diffusion"
    diffusion_steps_train: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    trunc_steps_train: int = 50
    trunc_step_infer: int = 8
    infer_steps: int = 2
    cascade_stages: int = 2
    norm_x_m: tuple[float, ...] = (-1.2, 55.7)
    norm_y_m: tuple[float, ...] = (-20.0, 26.0)
    anchor_embedding: bool = True
    anchor_pose_encoding: bool = False
    refiner_status_key: bool = False
    refiner_ffn_residual: bool = False
    refiner_dropout: float = 0.1
    # ---- HATNA
    hatna: bool = True
    hatna_kernel_size: int = 5
    hatna_sigma: float = 1.0
    hatna_alpha: float = 1.0
    hatna_eps: float = 1e-6
    hatna_gain: bool = True
    # ---- candidates, world model, scorer
    candidate_set: str = "unified"
    scorer_train_vocab: int | None = None
    scorer_train_refined: int | None = None
    train_anchors: int | None = None
    traj_enc_layers: int = 2
    wm_layers: int = 2
    wm_ffn: int = 512
    wm_dropout: float = 0.1
    score_hidden: int = 128
    metric_names: tuple[str, ...] = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
                                     "time_to_collision_within_bound", "comfort")
    decision: str = "sum_log"
    w_imitation: float = 0.05
    metric_weights: tuple[float, ...] = ()
    imitation_over: str = "candidates"
    # ---- losses
    lambda_traj: float = 4.0
    lambda_im: float = 0.01
    lambda_sim: float = 0.1
    lambda_lwm: float = 0.1
    lambda_bev: float = 10.0
    lambda_agent: float = 0.1
    focal_alpha: float = 0.5
    focal_gamma: float = 2.0
    agent_focal_alpha: float = 0.25
    wta_winner: str = "refined"
    # ---- TransFuser (NAVSIM's transfuser_config.py loss weights)
    tf_trajectory_weight: float = 10.0
    tf_agent_class_weight: float = 10.0
    tf_agent_box_weight: float = 1.0
    tf_bev_weight: float = 10.0
    # ---- ego-status MLP (NAVSIM's baseline agent)
    mlp_hidden: int = 512

    def __post_init__(self) -> None:
        def one_of(name, allowed):
            value = getattr(self, name)
            if value not in allowed:
                raise ConfigError(f"model.{name} = {value!r}", expected=f"one of {allowed}")
        one_of("kind", MODEL_KINDS)
        one_of("candidate_set", CANDIDATE_SETS)
        one_of("refiner", REFINERS)
        one_of("decision", DECISION_RULES)
        one_of("wta_winner", WTA_WINNERS)
        one_of("imitation_over", IMITATION_OVER)
        if len(self.resnet_layers) != 4:
            raise ConfigError(f"model.resnet_layers = {self.resnet_layers}", expected="4 stage depths, e.g. [3, 4, 6, 3]")
        if self.d_model % self.n_heads:
            raise ConfigError(f"model.d_model = {self.d_model} with n_heads = {self.n_heads}",
                              expected="d_model divisible by n_heads")
        if self.lidar_size // self.lidar_scale // 32 < self.bev_grid:
            raise ConfigError(f"model.bev_grid = {self.bev_grid} from a {self.lidar_size // self.lidar_scale}px LiDAR grid",
                              expected="bev_grid <= LiDAR pixels / 32 (the stride of the LiDAR ResNet)")
        if not 0 < self.trunc_step_infer < self.diffusion_steps_train or self.trunc_steps_train < 1:
            raise ConfigError(f"model.trunc_step_infer = {self.trunc_step_infer}",
                              expected=f"0 < t_tr < diffusion_steps_train = {self.diffusion_steps_train}")
        if self.infer_steps < 1 or self.infer_steps > self.trunc_step_infer:
            raise ConfigError(f"model.infer_steps = {self.infer_steps}", expected=f"1 .. trunc_step_infer")
        if self.hatna_kernel_size % 2 != 1:
            raise ConfigError(f"model.hatna_kernel_size = {self.hatna_kernel_size}", expected="an odd size (5)")
        if self.cascade_stages < 1:
            raise ConfigError(f"model.cascade_stages = {self.cascade_stages}", expected=">= 1")

    @property
    def num_candidates(self) -> int:
        """Candidates scored at test time: K (vocab or refined) or 2K (unified)."""
        return 2 * self.vocab_size if self.candidate_set == "unified" else self.vocab_size

    @property
    def weights(self) -> tuple[float, ...]:
        """The decision weight of every metric head (the configured ones, else default_metric_weight)."""
        if self.metric_weights and len(self.metric_weights) == len(self.metric_names):
            return self.metric_weights
        return tuple(default_metric_weight(n, self.metric_names) for n in self.metric_names)


#: [paper] score weights (NC 0.5, DAC 0.5, EP 1, TTC 1, comfort 1). The v2 sub-scores the paper does not
#: weigh follow the same rule: multiplicative metrics (DDC, TLC) 0.5 like NC/DAC, weighted ones (LK, HC) 1
#: like comfort. v1's DDC (weight 0 in PDMS) gets 0.
_DEFAULT_WEIGHTS = {
    "no_at_fault_collisions": 0.5, "drivable_area_compliance": 0.5, "ego_progress": 1.0,
    "time_to_collision_within_bound": 1.0, "comfort": 1.0, "driving_direction_compliance": 0.5,
    "traffic_light_compliance": 0.5, "lane_keeping": 1.0, "history_comfort": 1.0,
    "two_frame_extended_comfort": 1.0,
}


def default_metric_weight(name: str, names: tuple[str, ...] = ()) -> float:
    """The decision weight of a sub-score; v1's DDC (its targets hold `comfort`) weighs 0 as in PDMS."""
    if name == "driving_direction_compliance" and "comfort" in names:
        return 0.0
    return _DEFAULT_WEIGHTS.get(name, 0.0)


def metric_names_for(version: str) -> tuple[str, ...]:
    """The sub-scores of `cddrive cache-metrics` targets of a benchmark version (pipelines.pdm.config)."""
    if version not in TARGET_SUBSCORES:
        raise ConfigError(f"benchmark version {version!r}", expected="v1 or v2")
    return TARGET_SUBSCORES[version]
