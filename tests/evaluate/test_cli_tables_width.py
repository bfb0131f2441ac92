"""The paper's tables at the terminal's width (eval, ablate and pipeline share `print_metric_table`): full with
intervals where it fits, values alone below that, one block per row below that; a row label is never cut, no
line is wider than the console, and the files written keep the full layout."""
from __future__ import annotations

import io
import re

import pytest
from rich.console import Console
from typer.testing import CliRunner

from cddrive_cli import console as cli_console
from cddrive_cli.app import app
from cddrive_cli.console import BLOCKS, COMPACT, FULL, metric_table_layout, print_metric_table
from pipelines.evaluate.bootstrap import BootstrapConfig, Estimate
from pipelines.evaluate.tables import (PAPER_COLUMNS, Table, TableRow, cell_text, display_rows, table_blocks,
                                       table_markdown)

AGENTS = ("cddrive", "constant-velocity", "vocab-oracle")
#: per agent, NAVSIM-like cells (mean, lo, hi): the degenerate 100.0 [100.0, 100.0] makes the widest cells
CELLS = {"cddrive": (100.0, 100.0, 100.0), "constant-velocity": (92.2, 91.3, 92.7), "vocab-oracle": (38.3, 4.2, 100.0)}


def _table(version: str = "v2", agents=AGENTS, seeds: int = 1, labels=("Method",), title="Agents on synth_test") -> Table:
    columns = tuple(c for c, _ in PAPER_COLUMNS[version])
    rows = []
    for i, agent in enumerate(agents):
        m, lo, hi = CELLS[agent] if agent in CELLS else (90.0 + i, 85.0, 95.5)
        cells = tuple(Estimate(m, lo, hi, 0.4 if seeds > 1 else float("nan"), seeds) for _ in columns)
        row_labels = agent if isinstance(agent, tuple) else (agent,)
        rows.append(TableRow(row_labels, cells, 3, 0))
    return Table(title, tuple(labels), columns, tuple(rows), bootstrap=BootstrapConfig(50))


def _render(table: Table, width: int, full_table: str | None = "out/eval/table.md") -> tuple[str, str]:
    con = Console(width=width, record=True, file=io.StringIO(), soft_wrap=True)
    layout = print_metric_table(table, full_table=full_table, console=con)
    return layout, con.export_text()


def _row_line(text: str, cells) -> str:
    """The one line holding every cell of a row, in order, separated by blanks only."""
    pattern = re.compile(r"^\s*" + r"\s+".join(re.escape(c) for c in cells) + r"\s*$")
    hits = [line for line in text.splitlines() if pattern.match(line)]
    assert len(hits) == 1, (cells, text)
    return hits[0]


def _check_fits(text: str, width: int) -> None:
    assert "…" not in text
    too_long = [line for line in text.splitlines() if len(line) > width]
    assert not too_long, (width, too_long)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_80_columns_prints_every_name_and_value_on_one_line_per_agent(version):
    table = _table(version)
    layout, text = _render(table, 80)
    assert layout == COMPACT
    _check_fits(text, 80)
    for agent, row in zip(AGENTS, display_rows(table, intervals=False)):
        assert row[0] == agent
        line = _row_line(text, row)
        assert line.startswith(agent + " ")
    assert "Intervals left out to fit 80 columns; the full table: out/eval/table.md" in text
    assert "[lo, hi]: 95% bootstrap interval" in " ".join(text.split())  # the note's brackets are not markup
    assert "100.0 [100.0, 100.0]" in table_markdown(table)                 # the file keeps the intervals


def test_200_columns_prints_the_full_form_with_intervals():
    table = _table("v1")
    layout, text = _render(table, 200)
    assert layout == FULL
    _check_fits(text, 200)
    for row in display_rows(table):
        assert "[" in row[1]
        _row_line(text, row)
    assert "left out" not in text


def test_the_full_form_appears_exactly_when_it_fits():
    """v2 with three agents needs more than 200 columns with every interval: compact there, full once wide
    enough, and the switch is at the table's own width."""
    table = _table("v2")
    full_width = max(len(line) for line in _render(table, 1000)[1].splitlines()[1:4])
    assert full_width > 200
    assert metric_table_layout(table, full_width, Console(width=full_width)) == FULL
    assert metric_table_layout(table, full_width - 1, Console(width=full_width - 1)) == COMPACT
    layout, text = _render(table, 200)
    assert layout == COMPACT
    _check_fits(text, 200)
    layout, text = _render(table, full_width)
    assert layout == FULL
    _check_fits(text, full_width)
    for row in display_rows(table):
        _row_line(text, row)


@pytest.mark.parametrize("width", [40, 60])
def test_narrower_than_the_compact_table_one_block_per_agent(width):
    table = _table("v2")
    layout, text = _render(table, width)
    assert layout == BLOCKS
    _check_fits(text, width)
    lines = text.splitlines()
    for agent, row in zip(AGENTS, display_rows(table)):
        start = lines.index(agent)                       # the full name on a line of its own
        block = []
        for line in lines[start + 1:]:
            if not line.startswith("  "):
                break
            block.append(line)
        items = re.findall(r"(\S+) (\S+ \[[^]]+\])", " ".join(block))
        assert [c for c, _ in items] == list(table.value_columns)
        assert [v for _, v in items] == row[1:]
    assert "left out" not in text    # the blocks hold every interval


def test_long_labels_are_never_cut_and_long_paths_are_not_broken():
    long = "a-rather-long-agent-name-for-a-checkpoint"
    table = _table("v1", agents=("cddrive", long))
    path = "/tmp/some/deeply/nested/output/directory/of/an/eval/run/table.md"
    for width, want in ((60, BLOCKS), (80, COMPACT), (180, FULL)):
        layout, text = _render(table, width, full_table=path)
        assert layout == want
        _check_fits("\n".join(line for line in text.splitlines() if line != path), width)
        assert any(line.split()[:1] == [long] for line in text.splitlines()), text
        if layout == COMPACT:
            assert path in text.splitlines()       # on a line of its own, not broken


def test_ablate_tables_two_label_columns_seeds_and_ade():
    """Table 3 (two label columns, two seeds: '±'), the ADE table (metres, lower is better), Table 5."""
    t3 = _table("v1", agents=[("Vocab-only", "18"), ("Vocab-only", "36"), ("Diffusion-only", "18"),
                              ("Diffusion-only", "36"), ("CdDrive", "18+18")], seeds=2, labels=("Method", "#Traj."),
                title="Ablation on the candidate set (PDMS)")
    layout, text = _render(t3, 80)
    assert layout == COMPACT and "Intervals and seed spreads left out" in text
    _check_fits(text, 80)
    for row in display_rows(t3, intervals=False):
        _row_line(text, row)
    layout, text = _render(t3, 200)
    assert layout == FULL and "±0.4" in text
    _check_fits(text, 200)
    for row in display_rows(t3):
        _row_line(text, row)
    layout, text = _render(t3, 50)
    assert layout == BLOCKS and text.splitlines()[1] == "Method / #Traj.:"
    _check_fits(text, 50)
    assert "CdDrive / 18+18" in text.splitlines()
    ade = Table("ADE of the refinement strategies (m, selected refined trajectory)", ("Refinement strategy",),
                ("ADE",), (TableRow(("Regression-based refinement",), (Estimate(0.61, 0.52, 0.7),), 3, 0),
                           TableRow(("Diffusion-based refinement",), (Estimate(0.48, 0.4, 0.55),), 3, 0)),
                higher_is_better=False, decimals=2, unit="m", bootstrap=BootstrapConfig(50))
    layout, text = _render(ade, 80)
    assert layout == FULL
    _check_fits(text, 80)
    _row_line(text, ["Diffusion-based refinement", "0.48 [0.40, 0.55]"])


def test_blocks_are_pure_text_wrapped_between_items():
    table = _table("v2")
    lines = table_blocks(table, 46)
    assert lines[0] == "cddrive" and all(len(line) <= 46 for line in lines)
    items = [i for line in lines[1:] if line.startswith("  ") for i in line.strip().split("  ")]
    assert items[:2] == ["NC " + cell_text(table.rows[0].cells[0], 1), "DAC " + cell_text(table.rows[0].cells[1], 1)]
    assert table_blocks(table, 10)[1] == "  NC 100.0 [100.0, 100.0]"   # an item wider than the width stands alone


# --------------------------------------------------------------------------------------------------
# through the CLI: `cddrive eval` with COLUMNS
# --------------------------------------------------------------------------------------------------

@pytest.fixture
def stdout_console(monkeypatch):
    """A fresh stdout console for the run (the module's one may have fixed its width from COLUMNS at import)."""
    monkeypatch.delenv("COLUMNS", raising=False)
    monkeypatch.setattr(cli_console, "out", Console(soft_wrap=True, force_terminal=False, force_jupyter=False))


@pytest.mark.parametrize("columns,benchmark,layout", [(80, "v2", COMPACT), (200, "v1", FULL)])
def test_cli_eval_fits_columns(world, tmp_path, stdout_console, columns, benchmark, layout):
    out = tmp_path / "cv"
    result = CliRunner().invoke(app, ["eval", "--split", "synth_test", "--data-root", str(world), "--executor",
                                      "serial", "--bootstrap", "50", "--agent", "constant-velocity",
                                      "--benchmark", benchmark, "--out", str(out)], env={"COLUMNS": str(columns)})
    assert result.exit_code == 0, result.output
    text = result.stdout
    assert "…" not in text
    table_lines = text[:text.index("scenes planned")].splitlines()
    assert all(len(line) <= columns for line in table_lines if str(out) not in line), table_lines
    line = [ln for ln in table_lines if re.match(r"constant-velocity\s+\d", ln)]   # the row (the title starts so too)
    assert len(line) == 1, text
    values = line[0].split()[1:]
    n_columns = len(PAPER_COLUMNS[benchmark])
    if layout == COMPACT:
        assert len(values) == n_columns and all(re.fullmatch(r"\d+\.\d", v) for v in values), line
        assert f"Intervals left out to fit {columns} columns" in text and str(out / "table.md") in text
    else:
        assert len(re.findall(r"\d+\.\d \[\d+\.\d, \d+\.\d\]", line[0])) == n_columns, line
        assert "left out" not in text
    md_row = [ln for ln in (out / "table.md").read_text().splitlines() if ln.startswith("| constant-velocity |")]
    assert len(re.findall(r"\d \[\d+\.\d, \d+\.\d\]", md_row[0])) == n_columns   # the file keeps every interval
