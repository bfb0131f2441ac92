"""Figures of evaluation runs (matplotlib): BEV scene plots, the paper's qualitative panels, sub-score bars.

- `bev_figure`: one scene top-down in the ego frame (x forward up, y left to the left): the drivable map of
  the metric cache (roadblocks / lanes, intersections, car parks), the route centerline, red lights, the
  objects at t0, the vocabulary candidates (thin grey), the refined candidates coloured by the planner's
  predicted decision score, the selected trajectory (red) and the logged human one (green).
- `overcorrection_panel` (paper Fig. "over-correction"): scenes where the planner selected a vocabulary entry
  and the refined candidate of the same anchor lies farther from the human trajectory; green human, red the
  selected vocabulary entry, blue its refined candidate, a circle where they differ most.
- `hatna_panel` (paper Fig. "HATNA"): the refined candidates of the same scene from a planner with and one
  without HATNA, with the kink measure of each set (`kinks`: the largest turning angle between consecutive
  segments of a trajectory, origin included).
- `subscore_bars`: the paper's columns of several agents side by side, with their bootstrap intervals.
- `refinement_panel`: how far the refiner moves its anchors: a histogram (log metres) of every refined
  candidate's displacement from its anchor, per run, with `refinement_stats` (quantiles, and how much an
  anchor's offset varies across scenes: a refiner that ignores the scene moves each anchor the same way).
Inputs come from `cddrive eval` outputs (`candidates.parquet`, `scores.csv`) and the metric cache.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow.parquet as pq

from pipelines.core.errors import DataFormatError, MissingDataError
from pipelines.core.geometry import global_to_local
from pipelines.core.plotting import draw_ego, ego_axes, figure, with_origin
from pipelines.pdm.context import MapLayer, ScoringContext, StateIndex
from pipelines.planner.output import SOURCE_REFINED, SOURCE_VOCAB

from .bootstrap import BootstrapConfig
from .loop import CANDIDATES, average_displacement
from .results import SceneScores
from .tables import PAPER_COLUMNS, metric_table

_MAP_COLORS = {MapLayer.ROADBLOCK: "0.88", MapLayer.LANE: "0.88", MapLayer.LANE_CONNECTOR: "0.85",
               MapLayer.INTERSECTION: "0.80", MapLayer.CARPARK_AREA: "0.93"}
_AGENT_COLORS = {"vehicle": "tab:blue", "pedestrian": "tab:purple", "bicycle": "tab:cyan"}
HUMAN_INTERVAL_S = 0.5


@dataclass(frozen=True)
class CandidateSet:
    """One scene's candidates from candidates.parquet: poses (C, n, 3), source (C,), anchor (C,), score (C,)
    decision score, selected: index of the selected candidate."""

    token: str
    poses: np.ndarray
    source: np.ndarray
    anchor: np.ndarray
    score: np.ndarray
    selected: int


def read_candidates(eval_dir: str | Path, tokens: Sequence[str]) -> dict[str, CandidateSet]:
    """The candidates of `tokens` from an eval output (MissingDataError naming absent ones)."""
    path = Path(eval_dir) / CANDIDATES
    if not path.is_file():
        raise MissingDataError(f"no {CANDIDATES} in {eval_dir}", fix="run `cddrive eval` (without --no-candidates)")
    table = pq.read_table(path, filters=[("token", "in", list(tokens))])
    cols = table.to_pydict()
    out = {}
    toks = np.asarray(cols.get("token", []), dtype=object)
    for t in tokens:
        idx = np.flatnonzero(toks == t)
        if not len(idx):
            raise MissingDataError(f"scene {t} has no candidates in {path}",
                                   fix="choose scenes the agent planned (valid rows of scores.csv)")
        order = idx[np.argsort(np.asarray(cols["candidate"])[idx])]
        selected = np.asarray(cols["selected"])[order]
        out[t] = CandidateSet(t, np.asarray([cols["poses"][i] for i in order], dtype=np.float64),
                              np.asarray(cols["source"])[order], np.asarray(cols["anchor"])[order],
                              np.asarray(cols["decision_score"], dtype=np.float64)[order], int(np.argmax(selected)))
    return out


def kinks(poses: np.ndarray) -> np.ndarray:
    """The largest turning angle (rad) between consecutive segments of each trajectory, the origin included.

    Args:
        poses: (..., n, >=2) ego-frame poses.
    Returns:
        (...,) in [0, pi]; segments shorter than 1 cm are skipped (no direction).
    """
    xy = with_origin(poses)
    seg = np.diff(xy, axis=-2)                                        # (..., n, 2)
    length = np.hypot(seg[..., 0], seg[..., 1])
    heading = np.arctan2(seg[..., 1], seg[..., 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(heading, axis=-1))))  # (..., n - 1)
    ok = (length[..., 1:] > 0.01) & (length[..., :-1] > 0.01)
    return np.where(ok, turn, 0.0).max(axis=-1)


def _local_polygon(poly, origin: np.ndarray) -> np.ndarray:
    ext = np.asarray(poly.exterior.coords)[:, :2]
    pts = np.concatenate([ext, np.zeros((len(ext), 1))], axis=1)
    return global_to_local(pts, origin)[:, :2]


def _origin(ctx: ScoringContext) -> np.ndarray:
    return ctx.initial_state[[StateIndex.X, StateIndex.Y, StateIndex.HEADING]]


def _draw_scene(ax, ctx: ScoringContext, extent: tuple[float, float, float, float]) -> None:
    """Map, route centerline, red lights and objects at t0 of a scene, ego frame, clipped to extent."""
    from matplotlib.collections import PolyCollection
    origin = _origin(ctx)
    x0, x1, y0, y1 = extent
    polys, colors = [], []
    for poly, kind in zip(ctx.map_polygons, ctx.map_types):
        xy = _local_polygon(poly, origin)
        if xy[:, 0].max() < x0 or xy[:, 0].min() > x1 or xy[:, 1].max() < y0 or xy[:, 1].min() > y1:
            continue
        polys.append(xy[:, ::-1])
        colors.append(_MAP_COLORS.get(int(kind), "0.9"))
    ax.add_collection(PolyCollection(polys, facecolors=colors, edgecolors="0.75", linewidths=0.3, zorder=1))
    if len(ctx.centerline):
        c = global_to_local(np.asarray(ctx.centerline), origin)
        ax.plot(c[:, 1], c[:, 0], color="0.6", linestyle="--", linewidth=0.8, zorder=2, label="route centerline")
    red = [_local_polygon(poly, origin)[:, ::-1] for poly, step in zip(ctx.red_polygons, ctx.red_step) if int(step) == 0]
    ax.add_collection(PolyCollection(red, facecolors="tab:red", alpha=0.5, zorder=2))
    now = np.flatnonzero(np.asarray(ctx.obj_step) == 0)
    boxes = np.asarray(ctx.obj_box)[now]                                    # (A, 5) global centre boxes
    if len(boxes):
        local = global_to_local(boxes[None, :, :3], origin)[0]              # (A, 3)
        c, s_ = np.cos(local[:, 2]), np.sin(local[:, 2])
        half_l, half_w = boxes[:, 3] / 2, boxes[:, 4] / 2
        signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])             # FL, RL, RR, FR
        dx = signs[None, :, 0] * half_l[:, None]
        dy = signs[None, :, 1] * half_w[:, None]
        cx = local[:, :1] + dx * c[:, None] - dy * s_[:, None]
        cy = local[:, 1:2] + dx * s_[:, None] + dy * c[:, None]
        kinds = [str(ctx.track_type[ctx.obj_track[i]]) for i in now]
        ax.add_collection(PolyCollection(np.stack([cy, cx], axis=-1), facecolors=[_AGENT_COLORS.get(k, "tab:brown")
                                                                                   for k in kinds],
                                         alpha=0.75, edgecolors="k", linewidths=0.4, zorder=4))


def _extent(trajs: Sequence[np.ndarray], margin: float = 8.0) -> tuple[float, float, float, float]:
    pts = np.concatenate([with_origin(t).reshape(-1, 2) for t in trajs if t is not None and len(t)])
    x0, x1 = min(pts[:, 0].min(), -6.0) - margin, max(pts[:, 0].max(), 20.0) + margin
    y0, y1 = pts[:, 1].min() - margin, pts[:, 1].max() + margin
    half = max(y1 - y0, (x1 - x0) * 0.6) / 2                          # keep a readable aspect
    mid = (y0 + y1) / 2
    return x0, x1, mid - half, mid + half


def bev_figure(ctx: ScoringContext, *, candidates: CandidateSet | None = None, selected: np.ndarray | None = None,
               title: str | None = None, size_px: tuple[int, int] = (760, 860), ax=None):
    """One scene top-down (see the module docstring).

    Args:
        ctx: the scene's metric-cache context (map, objects, human future).
        candidates: the planner's candidates (None for single-trajectory agents).
        selected: (n, 3) selected trajectory (default: the candidates' selected one).
        ax: draw into these axes instead of a new figure.
    Returns:
        The Figure (or the axes' figure).
    """
    import matplotlib
    from matplotlib.collections import LineCollection
    if selected is None and candidates is not None:
        selected = candidates.poses[candidates.selected]
    human = ctx.human_future
    trajs = [selected, human] + ([] if candidates is None else [candidates.poses[candidates.source == SOURCE_REFINED]])
    extent = _extent(trajs)
    fig = ax.figure if ax is not None else figure(*size_px)
    ax = ax if ax is not None else fig.add_subplot(1, 1, 1)
    ego_axes(ax, grid=False, adjustable="box")
    _draw_scene(ax, ctx, extent)
    draw_ego(ax, zorder=6)
    if candidates is not None:
        vocab = candidates.source == SOURCE_VOCAB
        if vocab.any():
            ax.add_collection(LineCollection(with_origin(candidates.poses[vocab])[..., ::-1], colors="0.45",
                                             linewidths=0.4, alpha=0.35, zorder=5, label="vocabulary"))
        refined = candidates.source == SOURCE_REFINED
        if refined.any():
            s = candidates.score[refined]
            norm = matplotlib.colors.Normalize(vmin=float(np.min(s)), vmax=float(np.max(s)) + 1e-9)
            lc = LineCollection(with_origin(candidates.poses[refined])[..., ::-1], cmap="viridis", norm=norm,
                                linewidths=0.9, alpha=0.85, zorder=6, label="refined (by predicted score)")
            lc.set_array(s)
            ax.add_collection(lc)
            fig.colorbar(lc, ax=ax, fraction=0.04, pad=0.02, label="predicted decision score")
    if human is not None:
        h = with_origin(human)
        ax.plot(h[:, 1], h[:, 0], color="tab:green", linewidth=2.2, linestyle="--", zorder=7, label="human")
    if selected is not None:
        p = with_origin(selected)
        ax.plot(p[:, 1], p[:, 0], color="tab:red", linewidth=2.4, zorder=8, label="selected")
    ax.set_ylim(extent[0], extent[1])
    ax.set_xlim(extent[3], extent[2])                                 # inverted: y left to the left
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    ax.set_title(title or ctx.token, fontsize=9)
    return fig


# --------------------------------------------------------------------------------------------------
# qualitative panels
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class OverCorrection:
    """A scene where the selected vocabulary entry beats its own refined candidate (ADE to the human, m)."""

    token: str
    anchor: int
    ade_vocab: float
    ade_refined: float


def overcorrection_cases(candidates: dict[str, CandidateSet], contexts: dict[str, ScoringContext],
                         interval_s: float = 0.5, min_gap_m: float = 0.25) -> list[OverCorrection]:
    """Scenes whose selected candidate is a vocabulary entry and whose refined candidate of the same anchor is
    at least `min_gap_m` farther (ADE) from the human trajectory; worst first."""
    cases = []
    for t, cs in candidates.items():
        human = contexts[t].human_future
        if human is None or cs.source[cs.selected] != SOURCE_VOCAB:
            continue
        anchor = cs.anchor[cs.selected]
        pair = np.flatnonzero((cs.source == SOURCE_REFINED) & (cs.anchor == anchor))
        if not len(pair):
            continue
        ade = average_displacement(cs.poses[[cs.selected, pair[0]]], interval_s, human, HUMAN_INTERVAL_S)
        if ade[1] - ade[0] >= min_gap_m:
            cases.append(OverCorrection(t, int(anchor), float(ade[0]), float(ade[1])))
    return sorted(cases, key=lambda c: c.ade_vocab - c.ade_refined)


def _grid(n: int, panel_px: int = 420):
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig = figure(cols * panel_px, rows * int(panel_px * 1.15))
    return fig, [fig.add_subplot(rows, cols, i + 1) for i in range(n)]


def overcorrection_panel(cases: Sequence[OverCorrection], candidates: dict[str, CandidateSet],
                         contexts: dict[str, ScoringContext]):
    """Up to 6 over-correction scenes: human (green), selected vocabulary entry (red), its refined one (blue)."""
    from matplotlib.patches import Circle
    cases = list(cases)[:6]
    if not cases:
        raise DataFormatError("no over-correction scene among the given ones",
                              fix="choose more scenes, or a planner whose selection includes vocabulary entries")
    fig, axes = _grid(len(cases))
    for ax, case in zip(axes, cases):
        cs, ctx = candidates[case.token], contexts[case.token]
        vocab = cs.poses[cs.selected]
        refined = cs.poses[np.flatnonzero((cs.source == SOURCE_REFINED) & (cs.anchor == case.anchor))[0]]
        extent = _extent([vocab, refined, ctx.human_future])
        ego_axes(ax, grid=False, adjustable="box")
        _draw_scene(ax, ctx, extent)
        draw_ego(ax, zorder=6)
        for poses, color, label in ((ctx.human_future, "tab:green", "ground truth"),
                                    (vocab, "tab:red", "selected vocabulary"), (refined, "tab:blue", "diffusion")):
            p = with_origin(poses)
            ax.plot(p[:, 1], p[:, 0], color=color, linewidth=2.0, zorder=7, label=label)
        k = int(np.argmax(np.hypot(*(vocab[:, :2] - refined[:, :2]).T)))
        ax.add_patch(Circle((refined[k, 1], refined[k, 0]), 1.5, fill=False, edgecolor="red", linewidth=1.5, zorder=8))
        ax.set_ylim(extent[0], extent[1])
        ax.set_xlim(extent[3], extent[2])
        ax.set_title(f"{case.token}: ADE {case.ade_vocab:.2f} m vs {case.ade_refined:.2f} m", fontsize=8)
        ax.legend(loc="lower right", fontsize=6)
    fig.tight_layout()
    return fig


def hatna_panel(tokens: Sequence[str], with_hatna: dict[str, CandidateSet], without: dict[str, CandidateSet],
                contexts: dict[str, ScoringContext]):
    """Per scene, the refined candidates without (left) and with HATNA (right), titled with their mean kink."""
    from matplotlib.collections import LineCollection
    tokens = list(tokens)[:3]
    fig = figure(2 * 420, len(tokens) * 480)
    for r, t in enumerate(tokens):
        for c, (label, sets) in enumerate((("w/o HATNA", without), ("w/ HATNA", with_hatna))):
            ax = fig.add_subplot(len(tokens), 2, 2 * r + c + 1)
            cs = sets[t]
            refined = cs.poses[cs.source == SOURCE_REFINED]
            extent = _extent([refined, contexts[t].human_future], margin=4.0)
            ego_axes(ax, grid=False, adjustable="box")
            _draw_scene(ax, contexts[t], extent)
            draw_ego(ax, zorder=6)
            ax.add_collection(LineCollection(with_origin(refined)[..., ::-1], colors="tab:blue", linewidths=0.7,
                                             alpha=0.6, zorder=7))
            ax.set_ylim(extent[0], extent[1])
            ax.set_xlim(extent[3], extent[2])
            ax.set_title(f"{label}: mean kink {np.degrees(kinks(refined).mean()):.1f} deg\n{t}", fontsize=8)
    fig.tight_layout()
    return fig


def kinkiest_scenes(with_hatna: dict[str, CandidateSet], without: dict[str, CandidateSet], n: int = 3) -> list[str]:
    """Scenes where the refined set without HATNA is most kinked compared with the set with HATNA."""
    def mean_kink(cs: CandidateSet) -> float:
        refined = cs.poses[cs.source == SOURCE_REFINED]
        return float(kinks(refined).mean()) if len(refined) else 0.0
    common = [t for t in without if t in with_hatna]
    return sorted(common, key=lambda t: mean_kink(with_hatna[t]) - mean_kink(without[t]))[:n]


# --------------------------------------------------------------------------------------------------
# bars
# --------------------------------------------------------------------------------------------------

def subscore_bars(rows: Sequence[tuple[str, SceneScores]], config: BootstrapConfig = BootstrapConfig(),
                  size_px: tuple[int, int] = (1100, 460)):
    """The paper's columns (percent) of several agents side by side, error bars = bootstrap intervals.

    Args:
        rows: (label, per-scene results) per agent, all of one benchmark version and split.
    """
    if not rows:
        raise DataFormatError("no results to draw")
    table = metric_table("", ("Method",), [((label,), [s]) for label, s in rows], config=config)
    cols = [c for c, _ in PAPER_COLUMNS[rows[0][1].benchmark]]
    fig = figure(*size_px)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(rows)
    x = np.arange(len(cols))
    for i, r in enumerate(table.rows):
        mean = np.array([c.mean for c in r.cells])
        err = np.array([[c.mean - c.lo for c in r.cells], [c.hi - c.mean for c in r.cells]])
        err = np.where(np.isnan(err), 0.0, err)
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, mean, width, yerr=err, capsize=2, label=r.labels[0])
    ax.set_xticks(x, cols)
    ax.set_ylabel("percent (95% bootstrap interval)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, ncol=min(len(rows), 4), loc="lower left")
    ax.grid(True, axis="y", color="0.92")
    ax.set_axisbelow(True)
    fig.tight_layout()
    return fig


def refined_offsets(candidates: dict[str, CandidateSet]) -> list[tuple[int, np.ndarray]]:
    """(anchor, offset (n, 2)) of every refined candidate whose vocabulary entry is in the same set (a unified
    set holds both): offset = refined xy - anchor xy. Raises DataFormatError when a scene has refined
    candidates but no vocabulary entries, or when no refined candidate has its anchor beside it."""
    out = []
    for cs in candidates.values():
        is_v, is_r = cs.source == SOURCE_VOCAB, cs.source == SOURCE_REFINED
        if is_r.any() and not is_v.any():
            raise DataFormatError(f"scene {cs.token} has refined candidates but no vocabulary entries",
                                  expected="a unified candidate set (vocab + refined)",
                                  fix="evaluate with --candidate-set unified")
        vocab = {int(a): cs.poses[i, :, :2] for i, a in zip(np.flatnonzero(is_v), cs.anchor[is_v])}
        out += [(int(cs.anchor[i]), cs.poses[i, :, :2] - vocab[int(cs.anchor[i])])
                for i in np.flatnonzero(is_r) if int(cs.anchor[i]) in vocab]
    if not out:
        raise DataFormatError("no refined candidate with its anchor in these candidates",
                              expected="candidates.parquet of a unified set", fix="evaluate with --candidate-set unified")
    return out


def displacements(offsets: Sequence[tuple[int, np.ndarray]]) -> np.ndarray:
    """(R,) each refined candidate's mean over its n poses of |offset| (m), from `refined_offsets`."""
    return np.asarray([np.linalg.norm(o, axis=-1).mean() for _, o in offsets])


def refinement_stats(candidates: dict[str, CandidateSet],
                     offsets: Sequence[tuple[int, np.ndarray]] | None = None) -> dict[str, float | int]:
    """How far the refiner moves its anchors. A refined candidate's displacement is the mean over its n poses
    of |offset| (`refined_offsets`, computed here unless given). Returns the counts, the mean / median / 10th /
    90th percentile displacement (m) and `offset_scene_std_m`: per anchor, the standard deviation over scenes
    of its (n, 2) offset, averaged over poses, coordinates and anchors (0 when every anchor moves the same way
    in every scene, i.e. the refiner ignores the scene)."""
    offsets = refined_offsets(candidates) if offsets is None else offsets
    d = displacements(offsets)
    by_anchor: dict[int, list[np.ndarray]] = {}
    for a, o in offsets:
        by_anchor.setdefault(a, []).append(o)
    spread = [np.stack(v).std(axis=0).mean() for v in by_anchor.values() if len(v) > 1]
    return {"refined_candidates": int(d.size), "scenes": len(candidates), "mean_m": float(d.mean()),
            "median_m": float(np.median(d)), "p10_m": float(np.percentile(d, 10)), "p90_m": float(np.percentile(d, 90)),
            "offset_scene_std_m": float(np.mean(spread)) if spread else None}


def refinement_panel(runs: Sequence[tuple[str, np.ndarray, dict[str, float | int]]]):
    """Histogram (log-spaced bins, 1 mm .. 30 m) of every run's refined-to-anchor displacements.

    runs: (label, `displacements` (R,), `refinement_stats`) per run."""
    fig = figure(900, 420)
    ax = fig.add_subplot(1, 1, 1)
    bins = np.logspace(-3, np.log10(30.0), 61)
    for label, d, st in runs:
        ax.hist(np.clip(d, bins[0], bins[-1]), bins=bins, histtype="step", linewidth=1.6,
                label=f"{label}: median {st['median_m']:.3g} m, across-scene offset std {st['offset_scene_std_m'] or 0:.3g} m")
    ax.set_xscale("log")
    ax.set_xlabel("refined candidate to its anchor: mean displacement over the poses (m)")
    ax.set_ylabel("refined candidates")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, color="0.92")
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------------
# `cddrive plot`
# --------------------------------------------------------------------------------------------------

PANELS = ("bev", "bars", "overcorrection", "hatna", "refinement")


@dataclass(frozen=True)
class PlotConfig:
    """tokens: scene tokens separated by commas, or worst:N / best:N / random:N by the first run's score;
    panels: any of PANELS (hatna needs two runs: with HATNA first, without second); seed: of random:N;
    panel_scenes: scenes per qualitative panel."""

    tokens: str = "worst:4"
    panels: tuple[str, ...] = ("bev", "bars")
    seed: int = 0
    panel_scenes: int = 3

    def __post_init__(self) -> None:
        from pipelines.core.errors import ConfigError
        bad = [p for p in self.panels if p not in PANELS]
        if bad:
            raise ConfigError(f"unknown panel(s) {bad}", expected=f"any of {PANELS}")


def select_tokens(scores: SceneScores, spec: str, seed: int = 0) -> list[str]:
    """Tokens named by a spec: "a,b,c", or worst:N / best:N (by score, valid scenes) / random:N."""
    from pipelines.core.errors import ConfigError
    kind, _, count = spec.partition(":")
    if kind in ("worst", "best", "random") and count.isdigit():
        valid = np.flatnonzero(np.asarray(scores.valid))
        if kind == "random":
            pick = np.random.default_rng(seed).permutation(valid)
        else:
            order = np.argsort(scores.column("score")[valid], kind="stable")
            pick = valid[order if kind == "worst" else order[::-1]]
        return [str(scores.tokens[i]) for i in pick[:int(count)]]
    tokens = [t.strip() for t in spec.split(",") if t.strip()]
    known = set(scores.tokens.tolist())
    unknown = [t for t in tokens if t not in known]
    if not tokens or unknown:
        raise ConfigError(f"tokens {unknown or spec!r} are not scenes of these results",
                          expected="tokens of scores.csv, or worst:N, best:N, random:N")
    return tokens


def plot_runs(eval_dirs: Sequence[str | Path], out_dir: str | Path, config: PlotConfig = PlotConfig(), *,
              labels: Sequence[str] | None = None, cache_dir: str | Path | None = None) -> list[Path]:
    """Draw the chosen panels of one or more `cddrive eval` outputs into out_dir; returns the PNG paths."""
    from pipelines.core.errors import ConfigError
    from pipelines.core.manifest import read_manifest
    from pipelines.core.atomic import write_json_atomic
    from pipelines.core.plotting import save_figure
    from pipelines.pdm.store import MetricCacheStore

    from .loop import STAGE
    from .results import read_scores_csv
    dirs = [Path(d) for d in eval_dirs]
    if not dirs:
        raise ConfigError("no eval output given", fix="pass --scores DIR (a `cddrive eval` output) one or more times")
    manifests = [read_manifest(d, stage=STAGE) for d in dirs]
    scores = [read_scores_csv(d) for d in dirs]
    labels = list(labels) if labels else [m.inputs.get("agent", d.name) for m, d in zip(manifests, dirs)]
    version = manifests[0].dims.get("benchmark")
    store = MetricCacheStore(cache_dir or manifests[0].inputs["cache_dir"], version)
    out_dir = Path(out_dir)
    written: list[Path] = []
    if "bars" in config.panels:
        written.append(save_figure(subscore_bars(list(zip(labels, scores))), out_dir / "subscores.png"))
    tokens = select_tokens(scores[0], config.tokens, config.seed)
    contexts = {t: store.load(t) for t in tokens}
    if "bev" in config.panels:
        for d, label, sc in zip(dirs, labels, scores):
            has_cands = (d / CANDIDATES).is_file()
            cands = read_candidates(d, tokens) if has_cands else {}
            planned = set(np.asarray(sc.tokens)[np.asarray(sc.valid)].tolist())
            for t in tokens:
                if t not in planned:
                    continue
                s = sc.column("score")[list(sc.tokens).index(t)]
                fig = bev_figure(contexts[t], candidates=cands.get(t), title=f"{label}: {t} (score {s:.3f})")
                written.append(save_figure(fig, out_dir / f"bev_{_safe(label)}_{t}.png"))
    if "overcorrection" in config.panels:
        pool = [str(t) for t in np.asarray(scores[0].tokens)[np.asarray(scores[0].valid)]]
        cands = read_candidates(dirs[0], pool)
        ctxs = {t: store.load(t) for t in pool}
        cases = overcorrection_cases(cands, ctxs)
        written.append(save_figure(overcorrection_panel(cases[:config.panel_scenes], cands, ctxs),
                                   out_dir / "overcorrection.png"))
    if "hatna" in config.panels:
        if len(dirs) < 2:
            raise ConfigError("the hatna panel needs two runs", fix="pass --scores WITH_HATNA --scores WITHOUT_HATNA")
        common = sorted(set(np.asarray(scores[0].tokens)[np.asarray(scores[0].valid)].tolist())
                        & set(np.asarray(scores[1].tokens)[np.asarray(scores[1].valid)].tolist()))
        with_h, without = read_candidates(dirs[0], common), read_candidates(dirs[1], common)
        picks = kinkiest_scenes(with_h, without, config.panel_scenes)
        ctxs = {t: store.load(t) for t in picks}
        written.append(save_figure(hatna_panel(picks, with_h, without, ctxs), out_dir / "hatna.png"))
    if "refinement" in config.panels:
        runs = []
        for d, label, sc in zip(dirs, labels, scores):
            cands = read_candidates(d, [str(t) for t in np.asarray(sc.tokens)[np.asarray(sc.valid)]])
            offsets = refined_offsets(cands)
            runs.append((label, displacements(offsets), refinement_stats(cands, offsets)))
        written.append(save_figure(refinement_panel(runs), out_dir / "refinement.png"))
        written.append(write_json_atomic(out_dir / "refinement.json", {label: st for label, _, st in runs}))
    return written


def _safe(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in label)
