"""The paper's tables from per-scene results: numbers, intervals, and their CSV / Markdown / LaTeX renderings.

Columns (the paper's): v1 = Table 1 (NC, DAC, EP, TTC, Comf., PDMS), v2 = Table 2 (NC, DAC, DDC, TLC, EP,
TTC, LK, HC, EC, EPDMS); each the mean over valid scenes of NAVSIM's per-scene column, in percent with
one decimal (PDMS / EPDMS = the mean of the per-scene scores, as NAVSIM computes it, not a product of
means). Every number carries its 95% bootstrap interval over scenes (`bootstrap.py`), and the spread over
seeds where a row holds several training seeds; every table states how many scenes were invalid.
The ADE table is the same machinery in metres (lower is better, two decimals).

Files (`write_table`): <stem>.csv (one line per row: labels, each column's value, lo, hi[, seed_std],
n_scenes, n_invalid, n_seeds[, the paired difference of the headline column vs the reference row]),
<stem>.md (the table, its note, and the paired differences), <stem>.tex (a booktabs `tabular` in the
paper's layout, best value per column in bold).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from pipelines.core.atomic import write_text_atomic
from pipelines.core.errors import ConfigError, DataFormatError

from .bootstrap import BootstrapConfig, Estimate, estimate, paired_difference, resample_indices
from .results import SceneScores

#: (paper label, NAVSIM column) per benchmark version, in the paper's column order.
PAPER_COLUMNS = {
    "v1": (("NC", "no_at_fault_collisions"), ("DAC", "drivable_area_compliance"), ("EP", "ego_progress"),
           ("TTC", "time_to_collision_within_bound"), ("Comf.", "comfort"), ("PDMS", "score")),
    "v2": (("NC", "no_at_fault_collisions"), ("DAC", "drivable_area_compliance"),
           ("DDC", "driving_direction_compliance"), ("TLC", "traffic_light_compliance"), ("EP", "ego_progress"),
           ("TTC", "time_to_collision_within_bound"), ("LK", "lane_keeping"), ("HC", "history_comfort"),
           ("EC", "two_frame_extended_comfort"), ("EPDMS", "score")),
}


@dataclass(frozen=True)
class RowInput:
    """One row before estimation: its label cells and per-scene values per value column.

    values: column label -> (S, N) or (N,) per-scene values (S training seeds), NaN where missing.
    n_invalid: invalid (scene, seed) pairs; n_scenes: N.
    """

    labels: tuple[str, ...]
    values: Mapping[str, np.ndarray]
    n_scenes: int
    n_invalid: int


@dataclass(frozen=True)
class TableRow:
    labels: tuple[str, ...]
    cells: tuple[Estimate, ...]
    n_scenes: int
    n_invalid: int
    delta: Estimate | None = None


@dataclass(frozen=True)
class Table:
    """A table in the paper's layout; cell values already scaled (percent, or metres for ADE)."""

    title: str
    label_columns: tuple[str, ...]
    value_columns: tuple[str, ...]
    rows: tuple[TableRow, ...]
    higher_is_better: bool = True
    decimals: int = 1
    unit: str = "%"
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)
    reference: str | None = None

    @property
    def headline(self) -> str:
        return self.value_columns[-1]

    def row(self, *labels: str) -> TableRow:
        for r in self.rows:
            if r.labels == tuple(labels):
                return r
        raise KeyError(labels)

    def value(self, labels: Sequence[str], column: str) -> Estimate:
        return self.row(*labels).cells[self.value_columns.index(column)]


def scores_row(labels: Sequence[str], seeds: Sequence[SceneScores], tokens: Sequence[str] | None = None) -> RowInput:
    """A metric row from one agent's per-scene results (one SceneScores per training seed).

    Args:
        labels: the row's label cells.
        seeds: results of the same agent/variant, one per seed (aligned to `tokens`, default the first's).
    """
    if not seeds:
        raise DataFormatError(f"row {tuple(labels)} has no results")
    version = seeds[0].benchmark
    if any(s.benchmark != version for s in seeds):
        raise DataFormatError(f"row {tuple(labels)} mixes benchmark versions", expected="one version per table")
    tokens = list(seeds[0].tokens) if tokens is None else list(tokens)
    aligned = [s.align(tokens) for s in seeds]
    values = {label: np.stack([s.column(col) for s in aligned]) for label, col in PAPER_COLUMNS[version]}
    return RowInput(tuple(labels), values, len(tokens), sum(s.n_invalid for s in aligned))


def build_table(title: str, label_columns: Sequence[str], value_columns: Sequence[str], rows: Sequence[RowInput], *,
                config: BootstrapConfig = BootstrapConfig(), scale: float = 100.0, decimals: int = 1,
                unit: str = "%", higher_is_better: bool = True, reference: Sequence[str] | None = None) -> Table:
    """Estimate every cell (shared resample indices, so rows over the same scenes are paired).

    Args:
        reference: label cells of the row the others' headline column is compared with (paired bootstrap).
    """
    if not rows:
        raise DataFormatError(f"table {title!r} has no rows")
    n = rows[0].n_scenes
    for r in rows:
        if r.n_scenes != n:
            raise DataFormatError(f"table {title!r}: row {r.labels} covers {r.n_scenes} scenes, the first {n}",
                                  expected="every row over the same scenes", fix="evaluate all rows on one split")
        if len(r.labels) != len(label_columns):
            raise ConfigError(f"row {r.labels} has {len(r.labels)} label cells", expected=f"{len(label_columns)}")
    idx = resample_indices(n, config) if config.resamples else None
    ref = None
    if reference is not None:
        matches = [r for r in rows if r.labels == tuple(reference)]
        if not matches:
            raise ConfigError(f"reference row {tuple(reference)} is not in table {title!r}",
                              expected=f"one of {[r.labels for r in rows]}")
        ref = matches[0]
    out = []
    headline = value_columns[-1]
    for r in rows:
        cells = tuple(estimate(r.values[c], config, idx).scaled(scale) for c in value_columns)
        delta = None
        if ref is not None and r is not ref:
            delta = paired_difference(r.values[headline], ref.values[headline], config, idx).scaled(scale)
        out.append(TableRow(r.labels, cells, r.n_scenes, r.n_invalid, delta))
    return Table(title, tuple(label_columns), tuple(value_columns), tuple(out), higher_is_better, decimals, unit,
                 config, None if reference is None else " / ".join(reference))


def metric_table(title: str, label_columns: Sequence[str], entries: Sequence[tuple[Sequence[str], Sequence[SceneScores]]],
                 *, config: BootstrapConfig = BootstrapConfig(), reference: Sequence[str] | None = None) -> Table:
    """A table in the paper's metric layout for the entries' benchmark version (rows aligned by token)."""
    if not entries:
        raise DataFormatError(f"table {title!r} has no rows")
    first = entries[0][1][0]
    tokens = list(first.tokens)
    rows = [scores_row(labels, seeds, tokens) for labels, seeds in entries]
    columns = [label for label, _ in PAPER_COLUMNS[first.benchmark]]
    return build_table(title, label_columns, columns, rows, config=config, reference=reference)


# --------------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------------

def _fmt(v: float, decimals: int) -> str:
    return "n/a" if v is None or math.isnan(v) else f"{v:.{decimals}f}"


def _signed(v: float, decimals: int) -> str:
    return "n/a" if math.isnan(v) else f"{v:+.{decimals}f}"


def _best(table: Table) -> list[set[int]]:
    """Per value column, the row indices holding the best (rounded) value."""
    best = []
    for j in range(len(table.value_columns)):
        vals = [round(r.cells[j].mean, table.decimals) for r in table.rows]
        finite = [v for v in vals if not math.isnan(v)]
        if not finite:
            best.append(set())
            continue
        target = max(finite) if table.higher_is_better else min(finite)
        best.append({i for i, v in enumerate(vals) if v == target})
    return best


def cell_text(e: Estimate, decimals: int, intervals: bool = True) -> str:
    """'98.7 [98.5, 98.9]', with '±0.2' after the value when several seeds were run; '98.7' alone with
    `intervals=False` (the compact form a narrow terminal gets: no interval, no seed spread)."""
    text = _fmt(e.mean, decimals)
    if not intervals:
        return text
    if e.n_seeds > 1 and not math.isnan(e.seed_std):
        text += f" ±{e.seed_std:.{decimals}f}"
    if not math.isnan(e.lo):
        text += f" [{_fmt(e.lo, decimals)}, {_fmt(e.hi, decimals)}]"
    return text


def display_rows(table: Table, intervals: bool = True) -> list[list[str]]:
    """Rows of label cells then value cells as text (what the CLI prints and Markdown shows); values alone,
    without intervals and seed spread, with `intervals=False`."""
    return [list(r.labels) + [cell_text(c, table.decimals, intervals) for c in r.cells] for r in table.rows]


def table_note(table: Table) -> str:
    """Scenes, invalid scenes, interval and seed method, in one sentence."""
    n = table.rows[0].n_scenes
    invalid = {r.n_invalid for r in table.rows}
    if invalid == {0}:
        inv = "no scene invalid"
    elif len(invalid) == 1:
        inv = f"{invalid.pop()} invalid (failed to plan or score; left out of the means, as NAVSIM does)"
    else:
        inv = "invalid (failed to plan or score; left out of the means, as NAVSIM does): " + ", ".join(
            f"{' / '.join(r.labels)} {r.n_invalid}" for r in table.rows)
    seeds = max(c.n_seeds for r in table.rows for c in r.cells)
    parts = [f"{n} scenes, {inv}"]
    b = table.bootstrap
    if b.resamples:
        parts.append(f"[lo, hi]: {b.confidence:.0%} bootstrap interval over scenes ({b.resamples} resamples, "
                     f"seed {b.seed})")
    if seeds > 1:
        parts.append("± : standard deviation over training seeds")
    parts.append(f"values in {'percent' if table.unit == '%' else table.unit}; "
                 f"{'higher' if table.higher_is_better else 'lower'} is better")
    return "; ".join(parts) + "."


def table_blocks(table: Table, width: int) -> list[str]:
    """The table as text blocks, one per row, for a terminal narrower than the table: the row's labels on one
    line ('a / b' for several label columns, named once on a first line), then its 'NC 98.7 [98.5, 98.9]'
    items, indented by 2 and wrapped to `width` between items (an item is never split; one wider than the
    width stands alone on its line). Labels are never shortened.

    Returns the lines, without newlines.
    """
    gap, indent = "  ", "  "
    lines = [" / ".join(table.label_columns) + ":"] if len(table.label_columns) > 1 else []
    for r, text in zip(table.rows, display_rows(table)):
        lines.append(" / ".join(r.labels))
        line = ""
        for c, v in zip(table.value_columns, text[len(r.labels):]):
            item = f"{c} {v}"
            if line and len(indent + line + gap + item) > width:
                lines.append(indent + line)
                line = ""
            line = f"{line}{gap}{item}" if line else item
        lines.append(indent + line)
    return lines


def table_csv(table: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    seeds = max(c.n_seeds for r in table.rows for c in r.cells) > 1
    head = list(table.label_columns)
    for c in table.value_columns:
        head += [c, f"{c}_lo", f"{c}_hi"] + ([f"{c}_seed_std"] if seeds else [])
    head += ["n_scenes", "n_invalid", "n_seeds"]
    if table.reference:
        head += [f"delta_{table.headline}", f"delta_{table.headline}_lo", f"delta_{table.headline}_hi"]
    w.writerow(head)
    d = table.decimals
    for r in table.rows:
        line = list(r.labels)
        for e in r.cells:
            line += [_fmt(e.mean, d), _fmt(e.lo, d), _fmt(e.hi, d)] + ([_fmt(e.seed_std, d)] if seeds else [])
        line += [r.n_scenes, r.n_invalid, r.cells[0].n_seeds]
        if table.reference:
            line += ["", "", ""] if r.delta is None else [_fmt(r.delta.mean, d), _fmt(r.delta.lo, d),
                                                          _fmt(r.delta.hi, d)]
        w.writerow(line)
    return buf.getvalue()


def table_markdown(table: Table) -> str:
    best = _best(table)
    arrow = "↑" if table.higher_is_better else "↓"
    head = list(table.label_columns) + [f"{c} {arrow}" for c in table.value_columns]
    lines = [f"### {table.title}", "", "| " + " | ".join(head) + " |",
             "|" + "---|" * len(table.label_columns) + "---:|" * len(table.value_columns)]
    for i, (r, text) in enumerate(zip(table.rows, display_rows(table))):
        labels, vals = text[:len(r.labels)], text[len(r.labels):]
        vals = [f"**{v}**" if i in best[j] else v for j, v in enumerate(vals)]
        lines.append("| " + " | ".join(labels + vals) + " |")
    lines += ["", table_note(table)]
    deltas = [r for r in table.rows if r.delta is not None]
    if deltas:
        d = table.decimals
        lines += ["", f"Paired differences in {table.headline} against {table.reference} "
                      f"(same scenes, same resamples; an interval excluding 0 is a real difference):", ""]
        lines += [f"- {' / '.join(r.labels)}: {_signed(r.delta.mean, d)} [{_signed(r.delta.lo, d)}, "
                  f"{_signed(r.delta.hi, d)}]" for r in deltas]
    return "\n".join(lines) + "\n"


def _tex_escape(s: str) -> str:
    return (s.replace("\\", r"\textbackslash{}").replace("&", r"\&").replace("%", r"\%").replace("_", r"\_")
            .replace("#", r"\#"))


def table_latex(table: Table) -> str:
    """A booktabs tabular in the paper's layout (bold best per column, intervals in small type)."""
    best = _best(table)
    arrow = r"$\uparrow$" if table.higher_is_better else r"$\downarrow$"
    d = table.decimals
    spec = "l" * len(table.label_columns) + "|" + "c" * len(table.value_columns)
    lines = [f"% {_tex_escape(table.title)}: {_tex_escape(table_note(table))}",
             r"\begin{tabular}{" + spec + "}", r"\toprule",
             " & ".join([_tex_escape(c) for c in table.label_columns]
                        + [rf"\textbf{{{_tex_escape(c)}}}{arrow}" for c in table.value_columns]) + r" \\",
             r"\midrule"]
    for i, r in enumerate(table.rows):
        cells = []
        for j, e in enumerate(r.cells):
            v = _fmt(e.mean, d)
            v = rf"\textbf{{{v}}}" if i in best[j] else v
            if e.n_seeds > 1 and not math.isnan(e.seed_std):
                v += rf"$\pm${e.seed_std:.{d}f}"
            if not math.isnan(e.lo):
                v += rf"{{\scriptsize\,[{_fmt(e.lo, d)}, {_fmt(e.hi, d)}]}}"
            cells.append(v)
        lines.append(" & ".join([_tex_escape(x) for x in r.labels] + cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def write_table(table: Table, stem: str | Path) -> tuple[Path, Path, Path]:
    """Write <stem>.csv, <stem>.md and <stem>.tex atomically; returns their paths."""
    stem = Path(stem)
    path = lambda ext: stem.parent / f"{stem.name}{ext}"  # noqa: E731
    return (write_text_atomic(path(".csv"), table_csv(table)), write_text_atomic(path(".md"), table_markdown(table)),
            write_text_atomic(path(".tex"), table_latex(table)))
