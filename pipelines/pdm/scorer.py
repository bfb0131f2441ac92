"""Score trajectories the way NAVSIM evaluates them: v1 PDMS and v2 EPDMS per candidate.

Reproduces navsim/evaluate/pdm_score.py (`pdm_score`, human penalty filter post-fix 359c7f7),
PDMScorer.score_proposals / _aggregate_scores (v1) / _aggregate_pdm_scores (v2) and
`compute_final_scores` (v2 EC injection, one-stage 14-denominator rule), restated from
shared/spec/navsim-metrics.md sections 1.2, 3, 4 and 8.

Evaluation semantics (`score_trajectories`): every candidate k is scored as NAVSIM scores one agent
trajectory: stacked with the re-simulated PDM-Closed trajectory, EP normalised against PDM-Closed
only (a per-candidate decision, not a normalisation across K). All K candidates, PDM-Closed and (v2)
the human are simulated in one batch; all sub-metrics except EP are per-proposal and independent.
Traffic: v2 non-reactive log replay with the tracks overlapping the t0 ego footprint removed; v1 the
cached observation as is. Shapes: candidates K, 41 states at 10 Hz, sub-scores (K,).
"""
from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass

import numpy as np

from ..core.errors import ManifestMismatchError
from .comfort import history_comfort, history_states, is_comfortable, two_frame_extended_comfort
from .config import PDMConfig
from .context import SceneType, ScoringContext
from .metrics import (
    Observation,
    drivable_area_compliance,
    driving_direction_compliance,
    ego_areas,
    ego_coords,
    lane_keeping,
    map_index_of,
    no_at_fault_collisions,
    observation_from_context,
    raw_progress,
    time_to_collision,
    traffic_light_compliance,
)
from .simulation import local_poses_to_samples, pdm_closed_samples, simulate, validate_poses

# columns the human filter may set to 1 (every PDMResults column except the aggregates)
_FILTERABLE = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
)


@dataclass(frozen=True)
class SubScores:
    """Per-candidate sub-scores with NAVSIM's result names; each field (K,) float64.

    Fields a version does not define are None (v1: traffic_light_compliance, lane_keeping,
    history_comfort, two_frame_extended_comfort; v2: comfort). two_frame_extended_comfort is None
    when no previous frame was given. `ego_progress` is normalised by `score_trajectories`; from
    `score_states` it is the raw progress in metres (= progress_m) and `score` is None until
    `normalize_in_batch` or `aggregate` fills it.
    """

    version: str
    no_at_fault_collisions: np.ndarray
    drivable_area_compliance: np.ndarray
    driving_direction_compliance: np.ndarray
    ego_progress: np.ndarray
    time_to_collision_within_bound: np.ndarray
    progress_m: np.ndarray
    multiplicative_metrics_prod: np.ndarray
    traffic_light_compliance: np.ndarray | None = None
    lane_keeping: np.ndarray | None = None
    history_comfort: np.ndarray | None = None
    comfort: np.ndarray | None = None
    two_frame_extended_comfort: np.ndarray | None = None
    score: np.ndarray | None = None

    def as_dict(self) -> dict[str, np.ndarray]:
        """The defined (non-None) columns, name -> (K,) array."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name != "version" and getattr(self, f.name) is not None}

    def take(self, index) -> "SubScores":
        """Select candidates (any numpy index) from every column."""
        return dataclasses.replace(self, **{k: np.asarray(v)[index] for k, v in self.as_dict().items()})

    def __len__(self) -> int:
        return len(self.no_at_fault_collisions)


# --------------------------------------------------------------------------------------------------
# checks and cached per-context structures
# --------------------------------------------------------------------------------------------------


def check_version(context: ScoringContext, config: PDMConfig) -> None:
    """Raise ManifestMismatchError when a context of one version is scored with another."""
    if context.version != config.version:
        raise ManifestMismatchError(
            f"scene {context.token}: metric cache of benchmark {context.version} scored as {config.version}",
            expected=f"a {config.version} metric cache (v1 and v2 caches differ: PDM-Closed, horizon)",
            fix=f"rebuild the metric cache with --benchmark {config.version} or score with "
                f"--benchmark {context.version}",
        )


_OBS_CACHE: "weakref.WeakKeyDictionary[ScoringContext, dict]" = weakref.WeakKeyDictionary()


def context_observation(context: ScoringContext, config: PDMConfig) -> Observation:
    """The (cached) scoring observation of a context under a version's traffic semantics."""
    per = _OBS_CACHE.setdefault(context, {})
    key = (config.version, config.remove_initial_overlaps, config.has_traffic_lights, config.num_obs_steps)
    if key not in per:
        per[key] = observation_from_context(context, config)
    return per[key]


def context_history(context: ScoringContext, config: PDMConfig) -> np.ndarray | None:
    """The HC history states (H, 11) of a context, or None when it has no past trajectory."""
    if context.past_times_us is None or context.past_states is None or len(context.past_times_us) < 2:
        return None
    return history_states(context.past_times_us, context.past_states, config)


# --------------------------------------------------------------------------------------------------
# scoring of simulated states
# --------------------------------------------------------------------------------------------------


def score_states(
    context: ScoringContext,
    states: np.ndarray,
    config: PDMConfig,
    *,
    history: bool = True,
    observation: Observation | None = None,
) -> SubScores:
    """All per-proposal sub-metrics of simulated states (PDMScorer.score_proposals before aggregation).

    Args:
        context: scene context (map, centerline, history; observation unless `observation` is given).
        states: (K, 41, 11) simulated states.
        config: version config.
        history: v2 HC pads with the context's past trajectory (False: HC = 1, as in the human-filter
            run and inside PDM-Closed).
        observation: objects to score against (default: the context's, with the version's traffic rule).
    Returns:
        SubScores with ego_progress = raw progress (m) and score None.
    """
    states = np.asarray(states, dtype=np.float64)
    obs = observation if observation is not None else context_observation(context, config)
    midx = map_index_of(context)
    coords = ego_coords(states, config)  # (K, T, 5, 2)
    areas = ego_areas(coords, midx)
    nc, red_prefix = no_at_fault_collisions(states, coords, areas, obs, config)
    dac = drivable_area_compliance(areas)
    ddc = driving_direction_compliance(coords, areas, config)
    progress = raw_progress(coords, midx)
    ttc = time_to_collision(states, coords, areas, obs, midx, config)
    fields: dict = {}
    if config.version == "v1":
        mult = nc * dac
        fields["comfort"] = is_comfortable(states, config).astype(np.float64)
    else:
        tlc = traffic_light_compliance(coords, obs, red_prefix)
        mult = nc * dac * tlc * ddc
        fields["traffic_light_compliance"] = tlc
        fields["lane_keeping"] = lane_keeping(coords, areas, midx, config)
        hist = context_history(context, config) if history else None
        fields["history_comfort"] = history_comfort(states, hist, config)
    return SubScores(
        version=config.version,
        no_at_fault_collisions=nc,
        drivable_area_compliance=dac,
        driving_direction_compliance=ddc,
        ego_progress=progress.copy(),
        time_to_collision_within_bound=ttc,
        progress_m=progress,
        multiplicative_metrics_prod=mult,
        **fields,
    )


def normalize_progress(progress_m: np.ndarray, multiplicative: np.ndarray, normalizer_m: np.ndarray | float,
                       config: PDMConfig) -> np.ndarray:
    """EP from raw progress and a normaliser Z (spec 3.5 / 8.1).

    Args:
        progress_m: (K,) raw progress.
        multiplicative: (K,) product of the multiplier metrics.
        normalizer_m: Z, (K,) or scalar: max of raw * multiplier over the proposals scored together.
        config: version config (v1: masked numerator, 0 when non-compliant; v2: clipped ratio).
    Returns:
        (K,) EP.
    """
    z = np.broadcast_to(np.asarray(normalizer_m, dtype=np.float64), progress_m.shape)
    above = z > config.progress_distance_threshold_m
    safe = np.where(above, z, 1.0)
    if config.version == "v1":
        return np.where(above, progress_m * multiplicative / safe, np.where(multiplicative == 0.0, 0.0, 1.0))
    return np.where(above, np.clip(progress_m / safe, 0.0, 1.0), 1.0)


def aggregate(sub: SubScores, config: PDMConfig) -> SubScores:
    """Per-candidate score from the (normalised) sub-scores (spec 4.1 / 4.4).

    v1: NC * DAC * (5 TTC + 5 EP + 2 C + 0 DDC) / 12. v2: NC*DAC*TLC*DDC * (5 EP + 5 TTC + 2 LK + 2 HC
    [+ 2 EC]) / (14 or 16): the EC term and its weight are dropped when EC is None or NaN.
    """
    if config.version == "v1":
        w = (config.ttc_weight * sub.time_to_collision_within_bound + config.progress_weight * sub.ego_progress
             + config.comfort_weight * sub.comfort + config.driving_direction_weight * sub.driving_direction_compliance)
        den = config.ttc_weight + config.progress_weight + config.comfort_weight + config.driving_direction_weight
        score = sub.multiplicative_metrics_prod * w / den
    else:
        w = (config.progress_weight * sub.ego_progress + config.ttc_weight * sub.time_to_collision_within_bound
             + config.lane_keeping_weight * sub.lane_keeping + config.history_comfort_weight * sub.history_comfort)
        den = np.full(len(sub), config.progress_weight + config.ttc_weight + config.lane_keeping_weight
                      + config.history_comfort_weight)
        if sub.two_frame_extended_comfort is not None:
            ec = sub.two_frame_extended_comfort
            has = ~np.isnan(ec)
            w = w + np.where(has, config.two_frame_extended_comfort_weight * np.where(has, ec, 0.0), 0.0)
            den = den + np.where(has, config.two_frame_extended_comfort_weight, 0.0)
        score = sub.multiplicative_metrics_prod * w / den
    return dataclasses.replace(sub, score=score)


def normalize_in_batch(sub: SubScores, config: PDMConfig) -> SubScores:
    """PDMScorer semantics for one batch of proposals: EP normalised by the max over all K, then scored.

    This is a reduction across K (what PDM-Closed does over its 15 proposals, and what NAVSIM does
    over [PDM-Closed, agent]); v2's score here excludes EC (the scorer-internal `pdm_score`).
    """
    z = float(np.max(sub.progress_m * sub.multiplicative_metrics_prod)) if len(sub) else 0.0
    ep = normalize_progress(sub.progress_m, sub.multiplicative_metrics_prod, z, config)
    return aggregate(dataclasses.replace(sub, ego_progress=ep, two_frame_extended_comfort=None), config)


def apply_human_filter(agent: SubScores, human: SubScores) -> SubScores:
    """v2 human penalty filter, post-fix (spec 4.3): where the human's value is exactly 0, set 1.

    Args:
        agent: (K,) sub-scores (EP already normalised).
        human: (1,) sub-scores of the human run (single proposal, no history).
    Returns:
        Filtered SubScores with multiplicative_metrics_prod recomputed; score recomputed by `aggregate`.
    """
    changes = {}
    for name in _FILTERABLE:
        a, h = getattr(agent, name), getattr(human, name)
        if a is None or h is None:
            continue
        if float(np.asarray(h).reshape(-1)[0]) == 0.0:
            changes[name] = np.ones_like(a)
    if not changes:
        return agent
    out = dataclasses.replace(agent, **changes)
    prod = out.no_at_fault_collisions * out.drivable_area_compliance
    if out.driving_direction_compliance is not None and out.traffic_light_compliance is not None:
        prod = prod * out.driving_direction_compliance * out.traffic_light_compliance
    return dataclasses.replace(out, multiplicative_metrics_prod=prod)


# --------------------------------------------------------------------------------------------------
# NAVSIM evaluation of trajectories
# --------------------------------------------------------------------------------------------------


def simulate_trajectories(context: ScoringContext, local_poses: np.ndarray, interval_s: float,
                          config: PDMConfig, *, num_poses: int | None = None) -> np.ndarray:
    """Ego-frame trajectories -> simulated states (spec 1.2 + 1.6-1.8).

    Args:
        context: scene context (initial state, t0).
        local_poses: (K, n, 3) poses at interval_s, 0.. in the ego rear-axle frame (t0 excluded).
        interval_s: pose spacing.
        config: version config.
        num_poses: expected n (InvalidTrajectoryError if different).
    Returns:
        (K, 41, 11) simulated states.
    """
    poses = validate_poses(local_poses, context.token, num_poses)
    ref = local_poses_to_samples(context.initial_state, context.t0_us, poses, interval_s,
                                 config.num_states, config.dt_s)
    return simulate(context.initial_state, ref, config)


def _human_reference(context: ScoringContext, config: PDMConfig) -> np.ndarray | None:
    if context.human_future is None:
        return None
    human = validate_poses(context.human_future, context.token)
    return local_poses_to_samples(context.initial_state, context.t0_us, human, 0.5, config.num_states, config.dt_s)


def _score_human_states(context: ScoringContext, human_states: np.ndarray, config: PDMConfig) -> SubScores:
    sub = score_states(context, human_states, config, history=False)
    return normalize_in_batch(sub, config)


def score_human(context: ScoringContext, config: PDMConfig) -> SubScores | None:
    """The logged human trajectory scored as NAVSIM's filter run: one proposal, no history (spec 4.3).

    Returns:
        (1,) SubScores (EP from the single proposal, hence 1), or None when the scene has no human future.
    """
    check_version(context, config)
    ref = _human_reference(context, config)
    if ref is None:
        return None
    return _score_human_states(context, simulate(context.initial_state, ref, config), config)


def score_trajectories(
    context: ScoringContext,
    local_poses: np.ndarray,
    interval_s: float,
    config: PDMConfig,
    *,
    previous_states: np.ndarray | None = None,
    previous_t0_us: int | None = None,
    num_poses: int | None = None,
    human_filter: bool | None = None,
    return_states: bool = False,
) -> SubScores | tuple[SubScores, np.ndarray]:
    """Score K candidate trajectories of one scene with NAVSIM's evaluation semantics.

    Args:
        context: scene context of config.version.
        local_poses: (K, n, 3) poses in the ego rear-axle frame at t0 + interval_s * (1..n).
        interval_s: pose spacing (s).
        config: version config.
        previous_states: (41, 11) or (K, 41, 11) simulated states of the previous frame (v2 EC);
            None: EC is None and the v2 score uses the 14-weight denominator (one-stage rule).
        previous_t0_us: the previous frame's t0 (EC overlap = round(dt / 0.1)); default 0.5 s.
        num_poses: expected n for the stated sampling.
        human_filter: v2 human penalty filter (default: config.human_penalty_filter, original scenes only).
        return_states: also return the candidates' simulated states (K, 41, 11), e.g. as the next frame's
            `previous_states`.
    Returns:
        SubScores (K,): EP normalised per candidate against PDM-Closed only, score filled (and the states).
    Raises:
        ManifestMismatchError: context of another version. InvalidTrajectoryError: NaN/inf or mis-shaped poses.
    """
    check_version(context, config)
    poses = validate_poses(local_poses, context.token, num_poses)
    k = poses.shape[0]
    cand = local_poses_to_samples(context.initial_state, context.t0_us, poses, interval_s,
                                  config.num_states, config.dt_s)
    pdm = pdm_closed_samples(context.pdm_closed_poses, context.t0_us, config)[None]
    use_filter = config.human_penalty_filter if human_filter is None else human_filter
    use_filter = use_filter and context.scene_type == SceneType.ORIGINAL and context.human_future is not None
    refs = [pdm, cand]
    if use_filter:
        refs.append(_human_reference(context, config))
    states = simulate(context.initial_state, np.concatenate(refs, axis=0), config)  # (1 + K [+1], 41, 11)
    # every sub-metric but EP is per proposal, so the human row is scored in the same batch; its EP and HC
    # (1 in NAVSIM's single-proposal, history-free filter run) are never filtered and are not used
    sub_all = score_states(context, states, config, history=True)
    # EP: per candidate, normalised against {PDM-Closed, candidate}
    masked = sub_all.progress_m[: 1 + k] * sub_all.multiplicative_metrics_prod[: 1 + k]
    z = np.maximum(masked[0], masked[1:])
    agent = sub_all.take(slice(1, 1 + k))
    agent = dataclasses.replace(
        agent, ego_progress=normalize_progress(agent.progress_m, agent.multiplicative_metrics_prod, z, config))
    if use_filter:
        human = sub_all.take(slice(1 + k, None))
        human = dataclasses.replace(human, ego_progress=np.ones(1), history_comfort=np.ones(1))
        agent = apply_human_filter(agent, human)
    if config.version == "v2" and previous_states is not None:
        shift = None
        if previous_t0_us is not None:
            dt_frames_s = (int(context.t0_us) - int(previous_t0_us)) / 1e6
            shift = int(round(dt_frames_s / config.dt_s))
        ec = two_frame_extended_comfort(states[1:1 + k], np.asarray(previous_states, dtype=np.float64), config, shift)
        agent = dataclasses.replace(agent, two_frame_extended_comfort=ec)
    result = aggregate(agent, config)
    return (result, states[1:1 + k]) if return_states else result
