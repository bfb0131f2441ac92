"""Docs that cannot go stale: every `cddrive ...` command line of README.md, docs/ and examples/ names a real
subcommand and real options of it (read off the app's own Click objects, nothing is run), and every relative
link and image of those files resolves. The checks are pure functions in doc_checks.py; the tests at the end
show that they do catch a wrong flag, an unknown subcommand and a broken link."""
from __future__ import annotations

from pathlib import Path

import pytest
import typer.main

from cddrive_cli.app import app
from doc_checks import (REPO, broken_links, command_lines, command_problems, doc_files, slug, subcommands_used,
                        unknown_flags)

DOCS = doc_files()


@pytest.fixture(scope="module")
def root():
    """The app's root Click group (`cddrive`)."""
    return typer.main.get_command(app)


def _id(path: Path) -> str:
    return str(path.relative_to(REPO))


# ---------------------------------------------------------------------------------------------------------------
# the repository's docs


def test_docs_are_found():
    assert REPO / "README.md" in DOCS
    assert sum(len(command_lines(doc.read_text(encoding="utf-8"))) for doc in DOCS) > 10


@pytest.mark.parametrize("doc", DOCS, ids=_id)
def test_doc_command_lines_use_real_subcommands_and_flags(doc, root):
    problems = command_problems(doc, root)
    if problems:
        pytest.fail("command lines that the CLI would reject:\n" + "\n".join(problems), pytrace=False)


@pytest.mark.parametrize("doc", DOCS, ids=_id)
def test_doc_relative_links_resolve(doc):
    problems = broken_links(doc)
    if problems:
        pytest.fail("broken relative links:\n" + "\n".join(problems), pytrace=False)


def test_every_subcommand_is_documented(root):
    missing = set(root.commands) - subcommands_used(DOCS)
    assert not missing, f"subcommands no doc shows a command line of: {sorted(missing)}"



def long_prose_lines(path: Path, limit: int = 300) -> list[str]:
    """'file:line: N characters' for each line outside fenced code blocks longer than `limit`."""
    out, fenced = [], False
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced and len(line) > limit:
            out.append(f"{path.name}:{lineno}: {len(line)} characters")
    return out


def test_readme_is_a_front_door():
    readme = REPO / "README.md"
    assert len(readme.read_text().splitlines()) <= 350, "README.md is over 350 lines: move reference to docs/"


@pytest.mark.parametrize("doc", DOCS, ids=_id)
def test_no_prose_line_over_300_characters(doc):
    assert not long_prose_lines(doc)


def test_long_prose_lines_are_found_outside_code_only(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("short\n" + "a" * 301 + "\n```\n" + "b" * 400 + "\n```\n")
    assert long_prose_lines(doc) == ["x.md:2: 301 characters"]

# ---------------------------------------------------------------------------------------------------------------
# the checker itself

GOOD = r"""# Demo

Run `cddrive eval --help` or `cddrive train --preset ego-status-mlp`; `cddrive score`'s output, a path
`$NAVSIM_EXP_ROOT/cddrive`, `cddrive` and a flag `--out` alone are no commands to check.

```bash
$ cddrive synth --out <dir> --logs 2 \
    --no-lidar      # a comment naming --not-a-flag
COLUMNS=80 cddrive eval --split synth_test --out DIR --agent constant-velocity | tee log.txt
mkdir -p out && cddrive --verbose train --freeze-perception --train-perception --out=out/run 2>&1 > /dev/null
OMP_NUM_THREADS=1 torchrun --nproc_per_node 2 -m cddrive_cli.app train --out runs/x
cddrive synth [--cameras none|front|all] [--no-nav-splits]
cddrive <command> --help
echo ok; nice -n 5 cddrive plot --out x > log
# cddrive eval --commented-out
```

```toml
cddrive = "not a command"
```

```
cddrive plot           BEV plots of the planner's scenes -> png (--scores ...)
```
"""


def test_command_lines_takes_shell_lines_apart():
    lines = command_lines(GOOD)
    assert lines == [
        (3, ["eval", "--help"]),
        (3, ["train", "--preset", "ego-status-mlp"]),
        (3, ["score"]),
        (7, ["synth", "--out", "<dir>", "--logs", "2", "--no-lidar"]),
        (9, ["eval", "--split", "synth_test", "--out", "DIR", "--agent", "constant-velocity"]),
        (10, ["--verbose", "train", "--freeze-perception", "--train-perception", "--out=out/run"]),
        (11, ["-m cddrive_cli.app", "train", "--out", "runs/x"]),
        (12, ["synth", "[--cameras", "none|front|all]", "[--no-nav-splits]"]),
        (13, ["<command>", "--help"]),
        (14, ["plot", "--out", "x"]),
        (23, ["plot", "BEV", "plots", "of", "the", "planner's", "scenes", "->", "png", "(--scores", "...)"]),
    ]


def test_valid_doc_has_no_problems(tmp_path, root):
    doc = tmp_path / "good.md"
    doc.write_text(GOOD)
    assert command_problems(doc, root) == []


def test_wrong_flag_is_reported_with_file_line_and_flag(tmp_path, root):
    doc = tmp_path / "bad.md"
    doc.write_text("# Bad\n\n```bash\ncddrive eval --no-such-flag 1\n```\n")
    problems = command_problems(doc, root)
    assert len(problems) == 1
    assert problems[0].startswith(f"{doc}:4: --no-such-flag")
    assert "`cddrive eval`" in problems[0]


def test_wrong_flags_in_continuations_and_inline_code(tmp_path, root):
    doc = tmp_path / "bad.md"
    doc.write_text("Use `cddrive score --splitt navtest`.\n\n```bash\ncddrive train --out x \\\n"
                   "    --freeze-perceptions --help\ncddrive -q eval\n```\n")
    problems = command_problems(doc, root)
    assert [p.split(": ")[0] + ": " + p.split(": ")[1] for p in problems] == [
        f"{doc}:1: --splitt", f"{doc}:4: --freeze-perceptions", f"{doc}:6: -q"]
    assert "did you mean --split" in problems[0]
    assert "`cddrive train`" in problems[1] and "`cddrive`" in problems[2]


def test_flag_of_another_subcommand_is_reported(root):
    assert unknown_flags(["synth", "--agent", "cddrive"], root) == ["--agent: not an option of `cddrive synth`"]
    assert unknown_flags(["eval", "--agent", "cddrive", "--benchmark", "v2"], root) == []


def test_value_given_to_a_flag_is_reported(root):
    assert unknown_flags(["synth", "--no-lidar=1"], root) == [
        "--no-lidar: a flag of `cddrive synth`, it takes no value (--no-lidar=1)"]


def test_values_are_not_taken_for_flags(root):
    assert unknown_flags(["eval", "--out", "--not-a-flag-but-the-value"], root) == []
    assert unknown_flags(["eval", "--out", "x", "--", "--after-the-terminator"], root) == []


def test_unknown_subcommand_is_reported(tmp_path, root):
    doc = tmp_path / "bad.md"
    doc.write_text("Then run\n\n```console\n$ cddrive evaluate --split navtest\n```\n")
    problems = command_problems(doc, root)
    assert len(problems) == 1
    assert problems[0].startswith(f"{doc}:4: unknown subcommand 'evaluate' of `cddrive`")
    assert "did you mean" in problems[0] and "eval" in problems[0]


def test_python_m_of_a_package_without_main_is_reported(root):
    problems = unknown_flags(["-m cddrive_cli", "eval"], root)
    assert len(problems) == 1 and "python -m cddrive_cli" in problems[0]


def test_broken_links_are_reported(tmp_path):
    (tmp_path / "img").mkdir()
    (tmp_path / "img" / "ok.png").write_bytes(b"")
    (tmp_path / "other.md").write_text("# Other page\n\n## A `code` heading, with punctuation!\n")
    doc = tmp_path / "doc.md"
    doc.write_text(
        "# Top\n\n## Setup\n\n"
        "![ok](img/ok.png) ![missing](img/missing.png) [web](https://example.org/x) [mail](mailto:a@b.c)\n"
        "[here](#setup) [nowhere](#no-such-heading) [other](other.md#a-code-heading-with-punctuation)\n"
        "[gone](gone.md) [bad anchor](other.md#nope) <img src=\"img/nope.svg\" width=\"10\">\n"
        "`[in code](not/checked.md)`\n\n```\n[in a block](not/checked.md)\n```\n"
        "[ref]: img/ok.png\n[badref]: missing/ref.png\n")
    problems = broken_links(doc, repo=tmp_path)
    assert problems == [
        "doc.md:5: broken image img/missing.png (img/missing.png does not exist)",
        "doc.md:6: broken link #no-such-heading (no heading #no-such-heading in doc.md)",
        "doc.md:7: broken link gone.md (gone.md does not exist)",
        "doc.md:7: broken link other.md#nope (no heading #nope in other.md)",
        "doc.md:7: broken image img/nope.svg (img/nope.svg does not exist)",
        "doc.md:14: broken link missing/ref.png (missing/ref.png does not exist)",
    ]


def test_links_outside_the_repository_are_reported(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    (tmp_path / "outside.md").write_text("x")
    doc = repo / "doc.md"
    doc.write_text("[up](../outside.md)\n")
    problems = broken_links(doc, repo=repo)
    assert len(problems) == 1 and "../outside.md (outside the repository)" in problems[0]


def test_heading_slugs_follow_github():
    assert slug("`cddrive synth`") == "cddrive-synth"
    assert slug("Exit codes, failures, interrupts, workers") == "exit-codes-failures-interrupts-workers"
    assert slug("Results on the *synthetic* benchmark (v2)") == "results-on-the-synthetic-benchmark-v2"
    assert slug("`max_scenes` and __bold__") == "max_scenes-and-bold"
    assert slug("A [link](x.md) here") == "a-link-here"
