"""`cddrive ablate`: the paper's ablations from one TOML file, training what is missing, with intervals.

A config names training runs (each one `cddrive train` per seed) and the rows of the paper's tables are
inference-time variants of them (candidate set unified / vocab / refined, optionally a seeded subset of
anchors). Run roles the tables use (`name` of a run):

    cddrive     the paper's model (K = 256, HATNA on, diffusion refiner)       Tables 3, 4, 5, ADE, baselines
    k512        the same with a K = 512 vocabulary (its own targets/features)  Table 3 (#Traj. 512)
    no-hatna    HATNA off                                                      Table 4
    regression  the regression refiner (same decoder, no noise, one pass)      Table 5, ADE
    online-targets  sim heads trained on the refined candidates' PDM scores too (beyond the paper)
    ego-status-mlp  NAVSIM's ego-status MLP (preset ego-status-mlp)            baselines table

Table 3 (candidate set): Vocab-only K (cddrive, vocab), Vocab-only 2K (k512, vocab), Diffusion-only K
(cddrive, refined), Diffusion-only 2K (k512, refined), CdDrive K+K (cddrive, unified). Table 4: HATNA w/o
(no-hatna) and w/ (cddrive). Table 5: Regression / Diffusion x w/o Vocab (refined) / w/ Vocab (unified).
ADE table: the refined-only planners' ADE to the logged future (`ade = "selected"`: of the executed
trajectory; "min": the best refined candidate). Baselines table: CdDrive and its ablations beside the
ego-status MLP and the `baselines` agents (constant-velocity, human, pdm-closed, vocab-oracle).
A table whose runs are not configured is left out (logged). `extra` rows (any run, candidate set and
number of candidates) form an "inference variants" table.

Layout of `--out`: runs/<run>/seed<s>/ (train.toml, the trainer's outputs incl. last.pt, ablate.done.json),
evals/<row>/seed<s>/ (a `cddrive eval` output each, with eval.done.json), tables/<table>.{csv,md,tex},
ablations.md (all tables), summary.json. Finished runs and evaluations are skipped on a rerun (same resolved
config, same checkpoint); an interrupted training run is resumed (`--resume`).
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pyarrow.parquet as pq

from pipelines.core.atomic import write_json_atomic, write_text_atomic
from pipelines.core.config import layer_config
from pipelines.core.errors import ConfigError, DataFormatError, MissingDataError
from pipelines.core.executors import ExecutorConfig
from pipelines.core.progress import NullProgress, Progress
from pipelines.planner.checkpoint import LAST
from pipelines.planner.config import PlannerConfig
from pipelines.scenes.filters import Split
from pipelines.train.config import PATH_KEYS, TrainConfig
from pipelines.train.runs import Trainer, dump_toml, ensure_run, subprocess_trainer

from .agents import CANDIDATE_SETS
from .bootstrap import BootstrapConfig
from .compare import evaluate_once
from .loop import ADE_CSV, CANDIDATES, EvalConfig
from .results import SceneScores, read_scores_csv
from .sources import AgentSpec, FeatureSource, load_planner, open_feature_source, resolve_device
from .tables import PAPER_COLUMNS, RowInput, Table, build_table, scores_row, table_markdown, write_table

log = logging.getLogger(__name__)

CHECKPOINT = LAST  # what `cddrive train` writes into its run directory
TRAIN_DONE = "ablate.done.json"
BASELINES = ("constant-velocity", "human", "pdm-closed", "vocab-oracle")


@dataclass(frozen=True)
class RunSpec:
    """One training variant: name (a role above or any), preset, TOML overrides of the base train config,
    the feature store its evaluations read (default: [ablate].features)."""

    name: str
    preset: str | None = None
    train: Mapping[str, Any] = field(default_factory=dict)
    features: str | None = None


@dataclass(frozen=True)
class ExtraRow:
    """An inference-time variant for the extra table: run, candidate set, number of candidates."""

    name: str
    run: str = "cddrive"
    candidate_set: str = "unified"
    num_candidates: int | None = None


@dataclass(frozen=True)
class AblateConfig:
    """The [ablate] section.

    benchmark: v1 (the paper's ablations) or v2; split: the evaluated split; features: its feature store;
    train_features / val_features: the training and validation stores every run trains on (a run's `train`
    may name its own, e.g. a K = 512 vocabulary's); seeds: training seeds of every run; train_config: the base
    `cddrive train` TOML; preset: default preset;
    launcher: command prefix for training (e.g. ["torchrun", "--nproc_per_node", "8"]; default: this Python);
    device, batch_size: evaluation; reference: the run whose unified row the paired differences compare with;
    ade: "selected" | "min"; baselines: agents evaluated once beside the runs; vocab / targets: the vocabulary
    and the evaluated split's `cache-metrics` output (vocab-oracle); runs, extra: see RunSpec / ExtraRow.
    """

    benchmark: str = "v1"
    split: str = "synth_test"
    features: str | None = None
    train_features: str | None = None
    val_features: str | None = None
    seeds: tuple[int, ...] = (0,)
    train_config: str | None = None
    preset: str = "synth-small"
    launcher: tuple[str, ...] = ()
    device: str = "cpu"
    batch_size: int = 32
    reference: str = "cddrive"
    ade: str = "selected"
    baselines: tuple[str, ...] = ()
    vocab: str | None = None
    targets: str | None = None
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    runs: tuple[RunSpec, ...] = ()
    extra: tuple[ExtraRow, ...] = ()

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ConfigError("ablate.seeds is empty", expected="at least one training seed, e.g. [0]")
        names = [r.name for r in self.runs]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate run names in {names}", expected="one [[ablate.runs]] per name")
        if self.ade not in ("selected", "min"):
            raise ConfigError(f"ablate.ade = {self.ade!r}", expected="selected or min")
        for b in self.baselines:
            if b not in BASELINES:
                raise ConfigError(f"unknown baseline {b!r}", expected=f"one of {BASELINES}")
        for e in self.extra:
            if e.run not in names:
                raise ConfigError(f"extra row {e.name!r} names run {e.run!r}", expected=f"one of {names}")
            if e.candidate_set not in CANDIDATE_SETS:
                raise ConfigError(f"extra row {e.name!r}: candidate set {e.candidate_set!r}",
                                  expected=f"one of {CANDIDATE_SETS}")

    def run(self, name: str) -> RunSpec | None:
        return next((r for r in self.runs if r.name == name), None)


def ablate_config(section: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> AblateConfig:
    """AblateConfig from a TOML [ablate] section (runs and extra as arrays of tables) and CLI overrides."""
    section = dict(section)
    runs = tuple(layer_config(RunSpec, r) for r in section.pop("runs", []))
    extra = tuple(layer_config(ExtraRow, r) for r in section.pop("extra", []))
    return dataclasses.replace(layer_config(AblateConfig, section, overrides), runs=runs, extra=extra)


# --------------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------------

def _merge(base: dict, over: Mapping[str, Any]) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


#: the train TOML's section and the keys ablate sets per run (the seam to `cddrive train`, which reads
#: [train] and its [train.model] table, and takes out / features / val_features / vocab from [train] too)
TRAIN_SECTION, MODEL_TABLE, SEED_KEY, OUT_KEY = "train", "model", "seed", "out"


def _route(run: RunSpec) -> dict[str, Any]:
    """A run's `train` overrides as a [train] section: TrainConfig fields and the run's files stay in [train],
    PlannerConfig fields (e.g. hatna, refiner) go to [train.model], a `model` table merges into it.

    Raises:
        ConfigError: a key that is neither (named with the run), before anything is trained.
    """
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} | set(PATH_KEYS)
    model_fields = {f.name for f in dataclasses.fields(PlannerConfig)}
    section: dict[str, Any] = {}
    model: dict[str, Any] = {}
    for key, value in run.train.items():
        key = key.replace("-", "_")
        if key == MODEL_TABLE and isinstance(value, Mapping):
            model = _merge(model, value)
        elif key in train_fields and key != MODEL_TABLE:
            section[key] = value
        elif key in model_fields:
            model[key] = value
        else:
            raise ConfigError(f"run {run.name!r}: unknown train key {key!r}",
                              expected="a `cddrive train` [train] key (TrainConfig, or out / features / "
                                       "val_features / vocab) or a model key (PlannerConfig)")
    unknown = sorted(set(model) - model_fields)
    if unknown:
        raise ConfigError(f"run {run.name!r}: unknown model keys {unknown}", expected="PlannerConfig fields")
    if model:
        section[MODEL_TABLE] = model
    return section


def train_toml(config: AblateConfig, run: RunSpec, seed: int, run_dir: Path) -> str:
    """The resolved `cddrive train` config of one run.

    The base file (ablate.train_config), then [train] features / val_features of the ablation, then the
    run's overrides (`train = {...}`, routed by `_route`: e.g. `train = { hatna = false }` sets
    [train.model] hatna, `train = { epochs = 5 }` [train] epochs), then [train] seed and out (the run
    directory, where `cddrive train` writes last.pt).
    """
    base: dict = {}
    if config.train_config:
        path = Path(config.train_config)
        if not path.is_file():
            raise MissingDataError(f"base train config {path} does not exist", fix="set ablate.train_config")
        base = tomllib.loads(path.read_text(encoding="utf-8"))
    stores = {k: v for k, v in (("features", config.train_features), ("val_features", config.val_features)) if v}
    merged = _merge(base, {TRAIN_SECTION: stores})
    merged = _merge(merged, {TRAIN_SECTION: _route(run)})
    merged = _merge(merged, {TRAIN_SECTION: {SEED_KEY: seed, OUT_KEY: str(run_dir)}})
    return dump_toml(merged)


def ensure_trained(config: AblateConfig, run: RunSpec, seed: int, out_dir: Path, trainer: Trainer) -> tuple[Path, bool]:
    """Train one (run, seed) unless finished with the same resolved config (resumed when interrupted; a run
    of another config in the same directory is cleared first); returns (checkpoint, trained now)."""
    run_dir = out_dir / "runs" / run.name / f"seed{seed}"
    preset = run.preset or config.preset
    return ensure_run(run_dir, train_toml(config, run, seed, run_dir), preset, trainer, marker=TRAIN_DONE,
                      info={"run": run.name, "seed": seed})


# --------------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Row:
    """A table row to evaluate: name (its directory), run (None for a baseline agent), candidate set,
    number of candidates, baseline agent."""

    name: str
    run: str | None = None
    candidate_set: str = "unified"
    num_candidates: int | None = None
    agent: str | None = None


def planned_rows(config: AblateConfig) -> list[Row]:
    """Every row the tables need, once."""
    have = {r.name for r in config.runs}
    rows: list[Row] = []
    for run, sets in (("cddrive", CANDIDATE_SETS), ("k512", ("vocab", "refined")), ("regression", ("unified", "refined"))):
        if run in have:
            rows += [Row(f"{run}-{cs}", run, cs) for cs in sets]  # the candidate sets the tables use
    for run in ("no-hatna", "online-targets", "ego-status-mlp"):
        if run in have:
            rows.append(Row(f"{run}-unified", run))
    for r in config.runs:  # any other run, and the reference: its unified row
        if not any(x.run == r.name for x in rows) or (r.name == config.reference and
                                                       not any(x.name == f"{r.name}-unified" for x in rows)):
            rows.append(Row(f"{r.name}-unified", r.name))
    rows += [Row(e.name, e.run, e.candidate_set, e.num_candidates) for e in config.extra]
    rows += [Row(b, agent=b) for b in config.baselines]
    return rows


@dataclass
class AblateResult:
    out_dir: Path
    tables: dict[str, Table]
    trained: list[str]
    evaluated: list[str]
    skipped: list[str]
    missing_tables: list[str]
    paths: dict[str, Path]


def run_ablate(config: AblateConfig, split: Split, maps_root: str | Path | None, out_dir: str | Path, *,
               features_loader: Callable[[str], FeatureSource] | None = None, trainer: Trainer | None = None,
               planner_loader=None, vocabulary: np.ndarray | None = None, cache_dir: str | Path | None = None,
               executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress()) -> AblateResult:
    """Train what is missing, evaluate every row, and write the tables.

    Args:
        features_loader: feature-store path -> FeatureSource (default `open_feature_source`).
        trainer: (train.toml, preset, resume) -> None (default: `cddrive train` in a child process).
        planner_loader: (checkpoint, device) -> planner (default `load_planner`).
        vocabulary: (K, n, 3) for the vocab-oracle baseline.
        cache_dir: the split's metric cache (default <out>/metric_cache_<split>_<benchmark>).
    """
    for run in config.runs:  # every run's train keys are checked before the first run trains
        _route(run)
    out_dir = Path(out_dir)
    features_loader = features_loader or open_feature_source
    trainer = trainer or subprocess_trainer(config.launcher)
    planner_loader = planner_loader or load_planner
    cache_dir = Path(cache_dir) if cache_dir else out_dir / f"metric_cache_{split.name}_{config.benchmark}"
    resolve_device(config.device)  # CUDA asked for and absent: an error before anything trains
    if config.run(config.reference) is None:
        raise ConfigError(f"reference run {config.reference!r} is not among the runs {[r.name for r in config.runs]}",
                          fix="add an [[ablate.runs]] entry named like ablate.reference (cddrive by default)")
    checkpoints: dict[tuple[str, int], Path] = {}
    trained, evaluated, skipped = [], [], []
    for run in config.runs:
        for seed in config.seeds:
            ckpt, now = ensure_trained(config, run, seed, out_dir, trainer)
            checkpoints[(run.name, seed)] = ckpt
            (trained if now else skipped).append(f"train {run.name} seed {seed}")
    feature_cache: dict[str, FeatureSource] = {}

    def features_of(run: RunSpec) -> FeatureSource:
        path = run.features or config.features
        if not path:
            raise ConfigError(f"run {run.name} has no feature store to evaluate on",
                              fix="set ablate.features (or the run's features) to `cddrive cache-features` output of "
                                  f"split {config.split}")
        if path not in feature_cache:
            feature_cache[path] = features_loader(path)
        return feature_cache[path]

    eval_cfg = EvalConfig(config.benchmark, batch_size=config.batch_size, bootstrap=config.bootstrap)
    results: dict[str, list[Path]] = {}
    for row in planned_rows(config):
        seeds = config.seeds if row.run else (None,)
        results[row.name] = []
        for seed in seeds:
            ckpt = checkpoints[(row.run, seed)] if row.run else None
            row_dir = out_dir / "evals" / row.name / (f"seed{seed}" if seed is not None else "")
            results[row.name].append(row_dir)
            label = f"eval {row.name}" + ("" if seed is None else f" seed {seed}")

            if row.run:  # the checkpoint's kind (cddrive or ego-status-mlp) with the row's candidate set
                run = config.run(row.run)
                spec = AgentSpec(checkpoint=str(ckpt), device=config.device, candidate_set=row.candidate_set,
                                 num_candidates=row.num_candidates, subset_seed=seed or 0, name=row.name)
                ran = evaluate_once(spec, split, maps_root, cache_dir, row_dir, eval_cfg,
                                    features=lambda run=run: features_of(run),
                                    features_path=run.features or config.features, planner_loader=planner_loader,
                                    executor=executor, progress=progress, inputs={"ablate_row": row.name})
            else:
                ran = evaluate_once(AgentSpec(agent=row.agent, targets=config.targets), split, maps_root, cache_dir,
                                    row_dir, eval_cfg, vocabulary=vocabulary, executor=executor, progress=progress,
                                    inputs={"ablate_row": row.name})
            (evaluated if ran else skipped).append(label)
    tables, missing = build_tables(config, results)
    paths: dict[str, Path] = {}
    tdir = out_dir / "tables"
    for name, table in tables.items():
        paths[name] = write_table(table, tdir / name)[1]
    paths["ablations"] = write_text_atomic(out_dir / "ablations.md", "\n".join(table_markdown(t) for t in tables.values()))
    summary = {"tables": {name: {" / ".join(r.labels): {c: vars(e) for c, e in zip(t.value_columns, r.cells)}
                                 | {"n_invalid": r.n_invalid}
                                 for r in t.rows} for name, t in tables.items()},
               "missing_tables": missing, "trained": trained, "evaluated": evaluated, "skipped": skipped,
               "benchmark": config.benchmark, "split": config.split, "seeds": list(config.seeds)}
    paths["summary"] = write_json_atomic(out_dir / "summary.json", summary)
    return AblateResult(out_dir, tables, trained, evaluated, skipped, missing, paths)


# --------------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------------

def _seeds(results: Mapping[str, list[Path]], name: str) -> list[SceneScores]:
    return [read_scores_csv(d) for d in results[name]]


def _ade_values(results: Mapping[str, list[Path]], name: str, column: str, tokens: Sequence[str]) -> tuple[np.ndarray, int]:
    """(S, N) per-scene ADE of a row's seeds, aligned to `tokens` (NaN where a scene has none)."""
    out = []
    for d in results[name]:
        path = d / ADE_CSV
        if not path.is_file():
            raise MissingDataError(f"no {ADE_CSV} in {d}", fix="re-evaluate: the split needs logged futures")
        lines = path.read_text().splitlines()
        head = lines[0].split(",")
        if column not in head:
            raise DataFormatError(f"{path} has columns {head}", expected=f"a column {column}")
        j = head.index(column)
        vals = {ln.split(",")[0]: float(ln.split(",")[j] or "nan") for ln in lines[1:]}
        out.append([vals.get(t, np.nan) for t in tokens])
    arr = np.asarray(out, dtype=np.float64)
    return arr, int(np.isnan(arr).sum())


def build_tables(config: AblateConfig, results: Mapping[str, list[Path]]) -> tuple[dict[str, Table], list[str]]:
    """The paper's Tables 3, 4, 5, the ADE table, the baselines and extra tables from the evaluated rows."""
    have = set(results)
    b = config.bootstrap
    tables: dict[str, Table] = {}
    missing: list[str] = []
    tokens = list(read_scores_csv(results[f"{config.reference}-unified"][0]).tokens)  # every row aligned to these
    k = _num_anchors(results.get("cddrive-vocab", [None])[0])
    k2 = _num_anchors(results.get("k512-vocab", [None])[0])
    score_label = "PDMS" if config.benchmark == "v1" else "EPDMS"

    def table(name: str, title: str, labels: Sequence[str], rows: Sequence[tuple[Sequence[str], str]], reference=None):
        need = [r for _, r in rows]
        if not all(r in have for r in need):
            missing.append(f"{name} (needs {', '.join(r for r in need if r not in have)})")
            return
        entries = [scores_row(lab, _seeds(results, r), tokens) for lab, r in rows]
        tables[name] = build_table(title, labels, [c for c, _ in PAPER_COLUMNS[config.benchmark]], entries, config=b,
                                   reference=reference)

    table("table3_candidates", f"Ablation on the candidate set ({score_label})", ("Method", "#Traj."),
          [(("Vocab-only", str(k)), "cddrive-vocab"), (("Vocab-only", str(k2)), "k512-vocab"),
           (("Diffusion-only", str(k)), "cddrive-refined"), (("Diffusion-only", str(k2)), "k512-refined"),
           (("CdDrive", f"{k}+{k}"), "cddrive-unified")], reference=("CdDrive", f"{k}+{k}"))
    table("table4_hatna", f"Ablation of HATNA ({score_label})", ("HATNA",),
          [(("w/o",), "no-hatna-unified"), (("w/",), "cddrive-unified")], reference=("w/",))
    table("table5_refiner", f"Diffusion vs regression refiner, with and without the vocabulary ({score_label})",
          ("Refiner", "Candidates"),
          [(("Regression", "w/o Vocab"), "regression-refined"), (("Diffusion", "w/o Vocab"), "cddrive-refined"),
           (("Regression", "w/ Vocab"), "regression-unified"), (("Diffusion", "w/ Vocab"), "cddrive-unified")],
          reference=("Diffusion", "w/ Vocab"))
    if {"regression-refined", "cddrive-refined"} <= have:
        column = "ade_selected" if config.ade == "selected" else "min_ade_refined"
        rows = []
        for label, name in (("Regression-based refinement", "regression-refined"),
                            ("Diffusion-based refinement", "cddrive-refined")):
            vals, n_missing = _ade_values(results, name, column, tokens)
            rows.append(RowInput((label,), {"ADE": vals}, len(tokens), n_missing))
        tables["table_ade"] = build_table(f"ADE of the refinement strategies (m, {config.ade} refined trajectory)",
                                          ("Refinement strategy",), ("ADE",), rows, config=b, scale=1.0, decimals=2,
                                          unit="m", higher_is_better=False, reference=("Diffusion-based refinement",))
    else:
        missing.append("table_ade (needs regression and cddrive runs)")
    base_rows = [(("CdDrive (unified)",), "cddrive-unified"), (("Vocab-only",), "cddrive-vocab"),
                 (("Diffusion-only",), "cddrive-refined"), (("Regression refiner",), "regression-unified"),
                 (("HATNA off",), "no-hatna-unified"), (("Online targets",), "online-targets-unified"),
                 (("Ego-status MLP",), "ego-status-mlp-unified")]
    base_rows += [((b_name.replace("-", " ").capitalize(),), b_name) for b_name in config.baselines]
    present = [r for r in base_rows if r[1] in have]
    if len(present) > 1 and ("cddrive-unified" in have):
        table("table_baselines", f"CdDrive, its ablations and the baselines ({score_label})", ("Method",), present,
              reference=("CdDrive (unified)",))
    if "online-targets-unified" in have:
        table("table_online_targets", f"Sim heads trained on vocabulary targets only vs also on the refined "
                                      f"candidates' online PDM scores ({score_label})", ("Sim targets",),
              [(("vocab",), "cddrive-unified"), (("vocab+refined",), "online-targets-unified")],
              reference=("vocab",))
    if config.extra:
        table("table_inference_variants", f"Inference-time variants ({score_label})",
              ("Variant", "Run", "Candidates", "#Anchors"),
              [((e.name, e.run, e.candidate_set, "all" if e.num_candidates is None else str(e.num_candidates)), e.name)
               for e in config.extra])
    for m in missing:
        log.info("table left out: %s", m)
    return tables, missing


def _num_anchors(row_dir: Path | None) -> int | str:
    """The number of vocabulary candidates of an evaluated vocab-only row (from its candidates file)."""
    path = None if row_dir is None else row_dir / CANDIDATES
    if path is None or not path.is_file() or pq.ParquetFile(path).metadata.num_rows == 0:
        return "K"
    group = pq.ParquetFile(path).read_row_group(0, columns=["token", "anchor"])  # one planning batch
    tokens = np.asarray(group.column("token").to_pylist(), dtype=object)
    return int(len(set(np.asarray(group.column("anchor").to_pylist())[tokens == tokens[0]].tolist())))
