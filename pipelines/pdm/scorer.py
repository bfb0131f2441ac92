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
`evaluate` also scores NAVSIM's HumanAgent (the logged future as one more candidate of the batch) and every
result carries the per-candidate knife-edge bitmask `unstable` (pipelines.pdm.unstable).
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
from .unstable import MULTIPLIER_BITS, UNSTABLE_BITS, Unstable, bits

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
    `normalize_in_batch` or `aggregate` fills it. `unstable` (K,) int32 is the knife-edge bitmask of
    `pipelines.pdm.unstable` (0: every sub-score decided with margin).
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
    unstable: np.ndarray | None = None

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
    nc, red_prefix, nc_edge, red_edge = no_at_fault_collisions(states, coords, areas, obs, config,
                                                                return_unstable=True)
    dac = drivable_area_compliance(areas)
    ddc, ddc_edge = driving_direction_compliance(coords, areas, config, return_unstable=True)
    progress = raw_progress(coords, midx)
    ttc, ttc_edge = time_to_collision(states, coords, areas, obs, midx, config, return_unstable=True)
    unstable = (bits(nc_edge, Unstable.NO_AT_FAULT_COLLISIONS) | bits(ddc_edge, Unstable.DRIVING_DIRECTION_COMPLIANCE)
                | bits(ttc_edge, Unstable.TIME_TO_COLLISION_WITHIN_BOUND))
    fields: dict = {}
    if config.version == "v1":
        mult = nc * dac
        comfortable, c_edge = is_comfortable(states, config, return_unstable=True)
        fields["comfort"] = comfortable.astype(np.float64)
        unstable |= bits(c_edge, Unstable.COMFORT)
    else:
        tlc, tlc_edge = traffic_light_compliance(coords, obs, red_prefix, config, red_edge)
        mult = nc * dac * tlc * ddc
        fields["traffic_light_compliance"] = tlc
        fields["lane_keeping"], lk_edge = lane_keeping(coords, areas, midx, config, return_unstable=True)
        hist = context_history(context, config) if history else None
        fields["history_comfort"], hc_edge = history_comfort(states, hist, config, return_unstable=True)
        unstable |= (bits(tlc_edge, Unstable.TRAFFIC_LIGHT_COMPLIANCE) | bits(lk_edge, Unstable.LANE_KEEPING)
                     | bits(hc_edge, Unstable.HISTORY_COMFORT))
    return SubScores(
        version=config.version,
        no_at_fault_collisions=nc,
        drivable_area_compliance=dac,
        driving_direction_compliance=ddc,
        ego_progress=progress.copy(),
        time_to_collision_within_bound=ttc,
        progress_m=progress,
        multiplicative_metrics_prod=mult,
        unstable=unstable,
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
    ratio, small = _progress_branches(progress_m, multiplicative, np.where(above, z, 1.0), config)
    return np.where(above, ratio, small)


def _progress_branches(progress_m: np.ndarray, multiplicative: np.ndarray, z: np.ndarray, config: PDMConfig
                       ) -> tuple[np.ndarray, np.ndarray]:
    """EP when the normaliser z is above the 5 m threshold (the ratio) and when it is not. Each (K,)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        if config.version == "v1":
            return progress_m * multiplicative / z, np.where(multiplicative == 0.0, 0.0, 1.0)
        return np.clip(progress_m / z, 0.0, 1.0), np.ones_like(progress_m)


def progress_unstable(progress_m: np.ndarray, multiplicative: np.ndarray, multiplier_unstable: np.ndarray,
                      z: np.ndarray, z_lo: np.ndarray, z_hi: np.ndarray, config: PDMConfig) -> np.ndarray:
    """Which EPs sit on a knife edge: the normaliser within `distance_tol_m` of the 5 m threshold, or EP changing
    when the normaliser takes another value of its range [z_lo, z_hi] (set by multipliers on a knife edge) or, for
    v1's masked numerator, when a knife-edge multiplier of the candidate itself flips.

    Args:
        progress_m, multiplicative, multiplier_unstable: (K,) raw progress, multiplier product, whether a
            multiplier of the candidate is flagged; z, z_lo, z_hi: (K,) or scalar normaliser and its range.
    Returns:
        (K,) bool.
    """
    zb = np.broadcast_to(np.asarray(z, dtype=np.float64), np.shape(progress_m))
    near = np.abs(zb - config.progress_distance_threshold_m) <= config.knife_edge.distance_tol_m
    moved = (np.broadcast_to(z_lo, zb.shape) != zb) | (np.broadcast_to(z_hi, zb.shape) != zb)
    out = np.zeros(zb.shape, dtype=bool)
    rows = near | moved | np.asarray(multiplier_unstable, dtype=bool)
    if not rows.any():  # the usual case: nothing to vary
        return out
    ep = normalize_progress(progress_m, multiplicative, z, config)
    if near.any():  # the other side of the threshold
        ratio, small = _progress_branches(progress_m, multiplicative, zb, config)
        out |= near & ((ratio != ep) | (small != ep))
    other = np.where(multiplier_unstable, np.where(multiplicative == 0.0, 1.0, 0.0), multiplicative)
    for zz in (z_lo, z_hi):
        for mm in (multiplicative, other):
            out |= normalize_progress(progress_m, mm, zz, config) != ep
    return out


def masked_progress_range(sub: SubScores) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(masked, lowest, highest) raw progress x multiplier product per row: a row whose multipliers are on a
    knife edge may count 0 or its whole progress towards the EP normaliser. Each (K,)."""
    masked = sub.progress_m * sub.multiplicative_metrics_prod
    flagged = _multiplier_unstable(sub)
    return masked, np.where(flagged, 0.0, masked), np.where(flagged, sub.progress_m, masked)


def _multiplier_unstable(sub: SubScores) -> np.ndarray:
    if sub.unstable is None:
        return np.zeros(len(sub), dtype=bool)
    return (np.asarray(sub.unstable) & int(MULTIPLIER_BITS)) != 0


def _with_progress_unstable(sub: SubScores, flags: np.ndarray) -> SubScores:
    if sub.unstable is None:
        return sub
    return dataclasses.replace(sub, unstable=sub.unstable | bits(flags, Unstable.EGO_PROGRESS))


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


def score_bounds(sub: SubScores, config: PDMConfig) -> tuple[np.ndarray, np.ndarray]:
    """The lowest and highest score each row could have if its knife-edge sub-scores (`sub.unstable`) took any
    value in [0, 1]: (lo (K,), hi (K,)); both equal `aggregate(sub).score` where nothing is flagged."""
    flags = np.zeros(len(sub), dtype=np.int64) if sub.unstable is None else np.asarray(sub.unstable, np.int64)
    bounds = []
    for extreme in (0.0, 1.0):
        changes = {}
        for name, bit in UNSTABLE_BITS.items():
            value = getattr(sub, name, None)
            if value is not None:
                changes[name] = np.where(flags & bit, extreme, value)
        prod = np.ones(len(sub))
        for name in config.multipliers:
            prod = prod * changes.get(name, getattr(sub, name))
        bounds.append(aggregate(dataclasses.replace(sub, multiplicative_metrics_prod=prod, **changes), config).score)
    return bounds[0], bounds[1]


def normalize_in_batch(sub: SubScores, config: PDMConfig) -> SubScores:
    """PDMScorer semantics for one batch of proposals: EP normalised by the max over all K, then scored.

    This is a reduction across K (what PDM-Closed does over its 15 proposals, and what NAVSIM does
    over [PDM-Closed, agent]); v2's score here excludes EC (the scorer-internal `pdm_score`).
    """
    z = float(np.max(sub.progress_m * sub.multiplicative_metrics_prod)) if len(sub) else 0.0
    ep = normalize_progress(sub.progress_m, sub.multiplicative_metrics_prod, z, config)
    out = dataclasses.replace(sub, ego_progress=ep, two_frame_extended_comfort=None)
    if len(sub):
        _, lo, hi = masked_progress_range(sub)
        out = _with_progress_unstable(out, progress_unstable(
            sub.progress_m, sub.multiplicative_metrics_prod, _multiplier_unstable(sub), z, float(lo.max()),
            float(hi.max()), config))
    return aggregate(out, config)


def apply_human_filter(agent: SubScores, human: SubScores) -> SubScores:
    """v2 human penalty filter, post-fix (spec 4.3): where the human's value is exactly 0, set 1.

    Args:
        agent: (K,) sub-scores (EP already normalised).
        human: (1,) sub-scores of the human run (single proposal, no history).
    Returns:
        Filtered SubScores with multiplicative_metrics_prod recomputed; score recomputed by `aggregate`.
    """
    changes = {}
    unstable = None if agent.unstable is None else np.asarray(agent.unstable).copy()
    human_unstable = 0 if human.unstable is None else int(np.asarray(human.unstable).reshape(-1)[0])
    for name in _FILTERABLE:
        a, h = getattr(agent, name), getattr(human, name)
        if a is None or h is None:
            continue
        bit = UNSTABLE_BITS[name]
        if unstable is not None and human_unstable & bit:  # the filter itself is a coin flip here
            unstable |= np.where(np.asarray(a) != 1.0, bit, 0).astype(unstable.dtype)
        elif float(np.asarray(h).reshape(-1)[0]) == 0.0 and unstable is not None:
            unstable &= ~np.int32(bit)  # set to 1 whatever the candidate's knife edge
        if float(np.asarray(h).reshape(-1)[0]) == 0.0:
            changes[name] = np.ones_like(a)
    if unstable is not None:
        agent = dataclasses.replace(agent, unstable=unstable)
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


@dataclass(frozen=True, eq=False)
class Evaluation:
    """One scene's candidates scored the way NAVSIM evaluates an agent (`evaluate`).

    candidates: (K,) SubScores; states: (K, 41, 11) their simulated states;
    human: (1,) SubScores of the logged human as the v2 penalty filter scores it (alone, no history: HC 1, EP
        from the single proposal, hence 1 in v2), or None when the scene has no human future or it was not needed;
    human_agent: (1,) SubScores of NAVSIM's HumanAgent (the logged future as the agent's trajectory: EP against
        PDM-Closed, v2 filter and EC as for any candidate), or None when not asked for or the scene has no human
        future; human_agent_states: (41, 11) or None.
    """

    candidates: SubScores
    states: np.ndarray
    human: SubScores | None = None
    human_agent: SubScores | None = None
    human_agent_states: np.ndarray | None = None


def _extended_comfort(sub: SubScores, states: np.ndarray, previous_states: np.ndarray | None,
                      context: ScoringContext, previous_t0_us: int | None, config: PDMConfig) -> SubScores:
    """v2 EC of `states` against the previous frame's (None: EC stays None, the 14-weight denominator)."""
    if config.version != "v2" or previous_states is None:
        return sub
    shift = None
    if previous_t0_us is not None:
        dt_frames_s = (int(context.t0_us) - int(previous_t0_us)) / 1e6
        shift = int(round(dt_frames_s / config.dt_s))
    ec, edge = two_frame_extended_comfort(states, np.asarray(previous_states, dtype=np.float64), config, shift,
                                          return_unstable=True)
    unstable = None if sub.unstable is None else sub.unstable | bits(edge, Unstable.TWO_FRAME_EXTENDED_COMFORT)
    return dataclasses.replace(sub, two_frame_extended_comfort=ec, unstable=unstable)


def evaluate(
    context: ScoringContext,
    local_poses: np.ndarray,
    interval_s: float,
    config: PDMConfig,
    *,
    previous_states: np.ndarray | None = None,
    previous_t0_us: int | None = None,
    num_poses: int | None = None,
    human_filter: bool | None = None,
    human_agent: bool = False,
    previous_human_agent_states: np.ndarray | None = None,
) -> Evaluation:
    """Score K candidate trajectories of one scene with NAVSIM's evaluation semantics (and, asked, the HumanAgent).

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
        human_agent: also score the logged human future as one more candidate of the batch (NAVSIM's HumanAgent).
        previous_human_agent_states: (41, 11) the HumanAgent's states of the previous frame (its v2 EC).
    Returns:
        Evaluation: per-candidate SubScores (EP normalised per candidate against PDM-Closed only, score and the
        knife-edge bitmask filled) and simulated states; the HumanAgent's likewise.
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
    with_human = context.human_future is not None and (use_filter or human_agent)
    refs = [pdm, cand] + ([_human_reference(context, config)] if with_human else [])
    states = simulate(context.initial_state, np.concatenate(refs, axis=0), config)  # (1 + K [+1], 41, 11)
    # every sub-metric but EP is per proposal, so the human row is scored in the same batch; as the filter run it
    # has EP and HC 1 (NAVSIM's single-proposal, history-free run), as the HumanAgent it is a candidate
    sub_all = score_states(context, states, config, history=True)
    scene_ep = bits(np.full(len(sub_all), bool(context.pdm_closed_unstable)), Unstable.EGO_PROGRESS)
    sub_all = dataclasses.replace(sub_all, unstable=sub_all.unstable | scene_ep)
    pdm_masked, pdm_lo, pdm_hi = (a[0] for a in masked_progress_range(sub_all.take(slice(0, 1))))
    human = None
    if with_human:  # the filter's run: HC of no history (1), EP of the single proposal
        row = sub_all.take(slice(1 + k, 2 + k))
        human = normalize_in_batch(dataclasses.replace(
            row, history_comfort=np.ones(1), unstable=row.unstable & ~np.int32(Unstable.HISTORY_COMFORT)), config)
    human_filter_row = human if use_filter else None

    def as_agent(rows: slice, row_states: np.ndarray, previous: np.ndarray | None) -> SubScores:
        # EP: per candidate, normalised against {PDM-Closed, candidate}
        agent = sub_all.take(rows)
        masked, lo, hi = masked_progress_range(agent)
        z = np.maximum(pdm_masked, masked)
        agent = dataclasses.replace(
            agent, ego_progress=normalize_progress(agent.progress_m, agent.multiplicative_metrics_prod, z, config))
        agent = _with_progress_unstable(agent, progress_unstable(
            agent.progress_m, agent.multiplicative_metrics_prod, _multiplier_unstable(agent), z,
            np.maximum(pdm_lo, lo), np.maximum(pdm_hi, hi), config))
        if human_filter_row is not None:
            agent = apply_human_filter(agent, human_filter_row)
        agent = _extended_comfort(agent, row_states, previous, context, previous_t0_us, config)
        return aggregate(agent, config)

    result = as_agent(slice(1, 1 + k), states[1:1 + k], previous_states)
    if not (human_agent and with_human):
        return Evaluation(result, states[1:1 + k], human)
    prev_h = None if previous_human_agent_states is None else np.asarray(previous_human_agent_states)[None]
    human_row = as_agent(slice(1 + k, 2 + k), states[1 + k:2 + k], prev_h)
    return Evaluation(result, states[1:1 + k], human, human_row, states[1 + k])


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
    """Score K candidate trajectories of one scene with NAVSIM's evaluation semantics (`evaluate`).

    Args: as `evaluate`; return_states: also return the candidates' simulated states (K, 41, 11), e.g. as the
        next frame's `previous_states`.
    Returns:
        SubScores (K,): EP normalised per candidate against PDM-Closed only, score filled (and the states).
    """
    ev = evaluate(context, local_poses, interval_s, config, previous_states=previous_states,
                  previous_t0_us=previous_t0_us, num_poses=num_poses, human_filter=human_filter)
    return (ev.candidates, ev.states) if return_states else ev.candidates
