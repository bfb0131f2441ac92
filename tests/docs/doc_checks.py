"""Pure checks of the Markdown docs against the code: `cddrive ...` command lines and relative links.

Nothing here runs a command: command lines are read out of the Markdown and walked over the app's own Click
objects (`typer.main.get_command(app)`), option by option, the way Click's parser consumes them (an option
that takes a value consumes the next token, a flag does not), so a value is never mistaken for a flag.
The objects are used by duck typing (`.commands`, `.get_params`, `.opts` / `.secondary_opts`, `.is_flag`):
recent Typer builds them from its own vendored Click (`typer._click`), which are not `click.*` instances.

    command_lines(text)            -> [(lineno, argv)]   argv: the tokens after `cddrive` (or `-m cddrive_cli.app`)
    unknown_flags(argv, root)      -> ["--no-such-flag: not an option of `cddrive eval` ...", ...]
    command_problems(path, root)   -> ["README.md:871: cddrive eval: ...", ...]
    broken_links(path)             -> ["README.md:153: broken image docs/x.png (...)", ...]
"""
from __future__ import annotations

import difflib
import importlib.util
import re
import shlex
import unicodedata
from collections.abc import Iterator, Sequence
from pathlib import Path
from urllib.parse import unquote

REPO = Path(__file__).resolve().parents[2]

#: fenced blocks in these languages hold no shell command lines
NON_SHELL_LANGS = frozenset({"python", "py", "python3", "pycon", "toml", "yaml", "yml", "json", "jsonc", "ini",
                             "cfg", "csv", "tsv", "diff", "patch", "tex", "latex", "markdown", "md", "html",
                             "xml", "c", "cpp", "rust", "go", "js", "javascript", "ts", "mermaid"})
#: commands that run the next word as a program (`time cddrive ...`, `env X=1 cddrive ...`)
WRAPPERS = frozenset({"time", "nohup", "env", "sudo", "exec", "command", "nice"})
#: the modules `python -m` / `torchrun -m` may name to run the app
MODULES = ("cddrive_cli.app", "cddrive_cli")
SEPARATORS = frozenset({"|", "||", "&&", ";", "&", "|&"})

_FENCE = re.compile(r"^(\s*)(`{3,}|~{3,})\s*([^\s`{]*)")
_PROMPT = re.compile(r"^\s*(?:\([\w.-]+\)\s*)?[$%]\s+")       # "$ ", "% ", "(venv) $ "
_ENV = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
_REDIRECT = re.compile(r"^(?:\d*|&)(?:>>?|<)&?(.*)$")         # > f, >> f, 2>&1, &>f, < f
_FLAG = re.compile(r"^--?[A-Za-z0-9][\w.-]*(?:=.*)?$", re.S)
_PLACEHOLDER = re.compile(r"^(?:<.*>|[A-Z][A-Z0-9_]*|\.\.\.+|\{.*\}|\$.*)$")
_CODE_SPAN = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)


# ---------------------------------------------------------------------------------------------------------------
# Markdown structure


def _fence_lines(lines: Sequence[str]) -> Iterator[tuple[int, str, str | None]]:
    """(lineno, line, lang) per line; lang is None outside fenced code blocks, the info word inside ("" if none).
    Fence lines themselves are reported with lang None and an empty line."""
    fence: tuple[str, int] | None = None  # (char, length)
    lang = ""
    for lineno, line in enumerate(lines, 1):
        m = _FENCE.match(line)
        if fence is None:
            if m and not (m.group(2)[0] == "`" and "`" in line[m.end(2):]):
                fence, lang = (m.group(2)[0], len(m.group(2))), m.group(3).lower()
                yield lineno, "", None
            else:
                yield lineno, line, None
        else:
            if m and m.group(2)[0] == fence[0] and len(m.group(2)) >= fence[1] and not line[m.end(2):].strip():
                fence = None
                yield lineno, "", None
            else:
                yield lineno, line, lang


def _paragraphs(lines: Sequence[str]) -> Iterator[tuple[list[int], str]]:
    """Runs of non-blank lines outside fenced code: (line numbers, the lines joined with newlines)."""
    nums: list[int] = []
    texts: list[str] = []
    for lineno, line, lang in _fence_lines(lines):
        if lang is None and line.strip():
            nums.append(lineno)
            texts.append(line)
            continue
        if nums:
            yield nums, "\n".join(texts)
        nums, texts = [], []
    if nums:
        yield nums, "\n".join(texts)


def _lineno_at(nums: list[int], text: str, offset: int) -> int:
    return nums[text.count("\n", 0, offset)]


def code_spans(text: str) -> list[tuple[int, str]]:
    """(lineno, content) of every inline code span outside fenced blocks (spans may wrap lines)."""
    spans = []
    for nums, para in _paragraphs(text.splitlines()):
        for m in _CODE_SPAN.finditer(para):
            content = m.group(2).replace("\n", " ")
            if content.startswith(" ") and content.endswith(" ") and content.strip():
                content = content[1:-1]
            spans.append((_lineno_at(nums, para, m.start()), content))
    return spans


# ---------------------------------------------------------------------------------------------------------------
# command lines


def _strip_comment(line: str) -> str:
    """The line up to a shell comment (`#` at the start or after a blank, outside quotes)."""
    quote = None
    i = 0
    while i < len(line):
        c = line[i]
        if quote:
            if c == quote:
                quote = None
            elif c == "\\" and quote == '"':
                i += 1
        elif c == "\\":
            i += 1
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i]
        i += 1
    if quote:  # an apostrophe in prose ("NAVSIM's"): fall back to the first blank-preceded '#'
        m = re.search(r"(^|\s)#", line)
        return line[: m.start()] if m else line
    return line


def _tokens(line: str) -> list[str]:
    try:
        return shlex.split(line)
    except ValueError:  # unbalanced quotes (prose in a listing): plain words
        return line.split()


def _segments(tokens: list[str]) -> Iterator[list[str]]:
    """Split at pipes / && / ; and drop redirections (`> out.txt`, `2>&1`)."""
    seg: list[str] = []
    skip_next = False
    for tok in tokens:
        if skip_next:
            skip_next = False
            continue
        if tok in SEPARATORS:
            yield seg
            seg = []
            continue
        if tok.endswith(";") and len(tok) > 1:  # `echo ok; cddrive ...`
            seg.append(tok[:-1])
            yield seg
            seg = []
            continue
        m = _REDIRECT.match(tok)
        if m and not (tok.startswith("<") and tok.endswith(">") and len(tok) > 2):  # <dir> is a placeholder
            skip_next = not m.group(1)
            continue
        seg.append(tok)
    yield seg


def _app_argv(seg: list[str]) -> list[str] | None:
    """The app's arguments if the segment runs cddrive (`cddrive ...`, `X=1 cddrive ...`, `python -m
    cddrive_cli.app ...`, `torchrun ... -m cddrive_cli.app ...`), else None."""
    i = 0
    while i < len(seg) and (_ENV.match(seg[i]) or seg[i] in WRAPPERS):
        i += 1
        while seg[i - 1] in WRAPPERS and i < len(seg) and seg[i].startswith("-"):  # sudo -E, nice -n 5
            i += 2 if seg[i] == "-n" else 1
    seg = seg[i:]
    if not seg:
        return None
    if seg[0] == "cddrive" or seg[0].endswith("/bin/cddrive"):
        return seg[1:]
    for j in range(len(seg) - 1):
        if seg[j] == "-m" and seg[j + 1] in MODULES:
            return [f"-m {seg[j + 1]}", *seg[j + 2:]]  # the module is checked by unknown_flags
    return None


def _argvs(logical_line: str) -> Iterator[list[str]]:
    line = _PROMPT.sub("", logical_line, count=1)
    for seg in _segments(_tokens(line)):
        argv = _app_argv(seg)
        if argv:  # a bare `cddrive` names the program, it is no command line
            yield argv


def command_lines(text: str) -> list[tuple[int, list[str]]]:
    """Every cddrive command line of a Markdown text: (lineno, argv after `cddrive`).

    Lines of fenced code blocks (not those of non-shell languages), joined over trailing backslashes, and inline
    code spans that hold a command; comments, prompts, env-var prefixes, pipes, && chains and redirections are
    taken apart as a shell would."""
    out: list[tuple[int, list[str]]] = []
    lines = text.splitlines()
    pending: tuple[int, str] | None = None  # a logical line continued by a trailing backslash
    for lineno, line, lang in _fence_lines(lines):
        if lang is None or lang in NON_SHELL_LANGS:
            if pending:
                out.extend((pending[0], a) for a in _argvs(pending[1]))
                pending = None
            continue
        code = _strip_comment(line).rstrip()
        cont = code.endswith("\\") and not code.endswith("\\\\")
        if cont:
            code = code[:-1]
        start, joined = (pending[0], pending[1] + " " + code) if pending else (lineno, code)
        if cont:
            pending = (start, joined)
        else:
            pending = None
            out.extend((start, a) for a in _argvs(joined))
    if pending:
        out.extend((pending[0], a) for a in _argvs(pending[1]))
    for lineno, content in code_spans(text):
        content = content.replace("\\|", "|")
        out.extend((lineno, a) for a in _argvs(_strip_comment(content)))
    return sorted(out, key=lambda item: item[0])


def _is_group(cmd) -> bool:
    return isinstance(getattr(cmd, "commands", None), dict)


def _option_table(cmd, name: str) -> dict:
    """Every option name of a command (primary and secondary: --freeze-perception and --train-perception,
    short names, --help) -> its Option object."""
    ctx = cmd.context_class(cmd, info_name=name)
    table = {}
    for param in cmd.get_params(ctx):  # get_params adds --help
        if getattr(param, "param_type_name", None) == "option":
            for opt in [*param.opts, *param.secondary_opts]:
                table[opt] = param
    return table


def _takes_value(opt) -> bool:
    return not (opt.is_flag or opt.count)


def _suggest(word: str, choices: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(choices), n=3, cutoff=0.7)
    return f" (did you mean {', '.join(close)}?)" if close else ""


def _normalise(tok: str) -> str:
    if tok.startswith("[-"):  # an optional flag in usage style: [--no-lidar] / [--cameras none|front|all]
        tok = tok[1:].rstrip("]")
    if tok.startswith("-") and tok != "--" and not _FLAG.match(tok):
        return "VALUE"  # '->', '-1', '-' in prose or as values: never an option
    return tok


def _walk(cmd, path: str, args: list[str], problems: list[str]) -> None:
    table = _option_table(cmd, path)
    i = 0
    while i < len(args):
        tok = args[i]
        i += 1
        if tok == "--":
            return
        if not tok.startswith("-"):
            if _is_group(cmd):
                if _PLACEHOLDER.match(tok):
                    return  # `cddrive <command> --help`: nothing more to check
                sub = cmd.commands.get(tok)
                if sub is None:
                    problems.append(f"unknown subcommand {tok!r} of `{path}`{_suggest(tok, sorted(cmd.commands))}"
                                    f" (commands: {', '.join(sorted(cmd.commands))})")
                    return
                _walk(sub, f"{path} {tok}", args[i:], problems)
                return
            continue  # a positional argument
        name, eq, _ = tok.partition("=")
        opt = table.get(name)
        if opt is not None:
            if eq and not _takes_value(opt):
                problems.append(f"{name}: a flag of `{path}`, it takes no value ({tok})")
            elif _takes_value(opt) and not eq:
                if getattr(opt, "_flag_needs_value", False):  # optional value
                    i += 1 if i < len(args) and not args[i].startswith("-") else 0
                else:
                    i += opt.nargs
            continue
        if not tok.startswith("--") and not eq and len(tok) > 2:  # combined short options: -vq, -ofile
            rest = tok[1:]
            ok = True
            while rest:
                short = table.get("-" + rest[0])
                if short is None:
                    ok = False
                    break
                rest = rest[1:]
                if _takes_value(short):
                    if not rest:
                        i += short.nargs
                    break
            if ok:
                continue
        long_names = sorted(o for o in table if o.startswith("--"))
        problems.append(f"{name}: not an option of `{path}`{_suggest(name, long_names)}")


def unknown_flags(argv: Sequence[str], root, prog: str = "cddrive") -> list[str]:
    """Problems of one command line (argv after the program name) against the app's Click command tree: an
    unknown subcommand, or each option its (sub)command does not define. Empty when the line is valid."""
    args = list(argv)
    problems: list[str] = []
    if args and args[0].startswith("-m "):  # the marker _app_argv puts for `python -m <module>`
        module = args.pop(0)[3:]
        prog = f"python -m {module}"
        if importlib.util.find_spec(module + ".__main__" if module == "cddrive_cli" else module) is None:
            problems.append(f"`python -m {module}` cannot run: no such module (use `-m cddrive_cli.app`)")
            return problems
    _walk(root, prog, [_normalise(t) for t in args], problems)
    return problems


def command_problems(path: Path, root) -> list[str]:
    """`file:line: <command>: <problem>` for every invalid cddrive command line of a Markdown file."""
    rel = _rel(path)
    out = []
    for lineno, argv in command_lines(path.read_text(encoding="utf-8")):
        out.extend(f"{rel}:{lineno}: {problem}" for problem in unknown_flags(argv, root))
    return out


def subcommands_used(paths: Sequence[Path]) -> set[str]:
    used = set()
    for path in paths:
        for _, argv in command_lines(path.read_text(encoding="utf-8")):
            words = [a for a in argv if not a.startswith("-")]
            if words:
                used.add(words[0])
    return used


# ---------------------------------------------------------------------------------------------------------------
# links and anchors

_LINK_TARGET = re.compile(r"\]\(\s*(<[^>\n]*>|[^)\s]+)(?:\s+(?:\"[^\"]*\"|'[^']*'|\([^)]*\)))?\s*\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.M)
_HTML_ATTR = re.compile(r"<(?:img|a|source|video|audio|link)\b[^>]*?\b(src|href|srcset)\s*=\s*[\"']([^\"']+)[\"']",
                        re.I | re.S)
_HTML_ID = re.compile(r"<[a-z][^>]*?\b(?:id|name)\s*=\s*[\"']([^\"']+)[\"']", re.I)
_SCHEME = re.compile(r"^(?:[a-zA-Z][a-zA-Z0-9+.-]*:|//)")
_ATX = re.compile(r"^\s{0,3}(#{1,6})(?:\s+(.*?))?(?:\s+#+)?\s*$")
_SETEXT = re.compile(r"^\s{0,3}(=+|-+)\s*$")


def _rel(path: Path, repo: Path = REPO) -> str:
    try:
        return str(path.resolve().relative_to(repo.resolve()))
    except ValueError:
        return str(path)


def _without_code(text: str) -> str:
    """The text with fenced blocks blanked and inline code spans replaced by spaces (line numbers kept)."""
    lines = [line if lang is None else "" for _, line, lang in _fence_lines(text.splitlines())]
    return _CODE_SPAN.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), "\n".join(lines))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading's text: markup dropped, lower-cased, punctuation other than - and _ removed,
    each space a hyphen."""
    parts = re.split(r"(`+[^`]*`+)", heading)
    text = []
    for part in parts:
        if part.startswith("`"):
            text.append(part.strip("`"))
            continue
        part = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", part)  # links and images -> their text
        part = re.sub(r"<[^>]+>", "", part)  # html tags
        part = re.sub(r"(?<![\w])_+|_+(?![\w])", "", part)  # _emphasis_ (not snake_case)
        text.append(part)
    out = []
    for c in "".join(text).strip().lower():
        cat = unicodedata.category(c)
        if c in " -_" or cat[0] in "LNM":
            out.append("-" if c == " " else c)
    return "".join(out)


def anchors(path: Path) -> set[str]:
    """The anchors GitHub gives a Markdown file: heading slugs (duplicates -1, -2, ...) and explicit ids."""
    text = path.read_text(encoding="utf-8")
    headings = []
    prev = ""
    for _, line, lang in _fence_lines(text.splitlines()):
        if lang is not None:
            prev = ""
            continue
        m = _ATX.match(line)
        if m:
            headings.append(m.group(2) or "")
        elif _SETEXT.match(line) and prev.strip() and not _ATX.match(prev) and not prev.lstrip().startswith(
                ("-", "*", "+", ">", "|")):
            headings.append(prev.strip())
        prev = line
    seen: dict[str, int] = {}
    out = set()
    for h in headings:
        s = slug(h)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    out.update(a.lower() for a in _HTML_ID.findall(_without_code(text)))
    return out


def link_targets(text: str) -> list[tuple[int, str, str]]:
    """(lineno, kind, target) of every link, image, reference definition and html src/href outside code."""
    clean = _without_code(text)
    found = []

    def lineno(offset: int) -> int:
        return clean.count("\n", 0, offset) + 1

    for m in _LINK_TARGET.finditer(clean):
        start = clean.rfind("[", 0, m.start())
        kind = "image" if start > 0 and clean[start - 1] == "!" else "link"
        found.append((m.start(1), kind, m.group(1).strip("<>")))
    for m in _REF_DEF.finditer(clean):
        found.append((m.start(1), "link", m.group(1).strip("<>")))
    for m in _HTML_ATTR.finditer(clean):
        value = m.group(2)
        if m.group(1).lower() == "srcset":
            value = value.split(",")[0].split()[0]
        found.append((m.start(2), "image" if m.group(1).lower() != "href" else "link", value))
    return [(lineno(offset), kind, target) for offset, kind, target in sorted(found)]


def broken_links(path: Path, check_anchors: bool = True, repo: Path = REPO) -> list[str]:
    """`file:line: broken link|image <target> (...)` for every relative link of a Markdown file that does not
    resolve (relative to the file's folder; a leading / is the repository root); http(s), mailto and other
    schemes are not followed. With check_anchors, `#anchor` (alone or after a .md path) must be a heading of
    the target file."""
    path = path.resolve()
    repo = repo.resolve()
    rel = _rel(path, repo)
    problems = []
    known: dict[Path, set[str]] = {}
    for lineno, kind, target in link_targets(path.read_text(encoding="utf-8")):
        if not target or _SCHEME.match(target):
            continue
        where, _, anchor = target.partition("#")
        where = unquote(where.split("?", 1)[0])
        if where:
            dest = (repo / where.lstrip("/")) if where.startswith("/") else (path.parent / where)
            dest = Path(dest).resolve()
            if not dest.is_relative_to(repo):
                problems.append(f"{rel}:{lineno}: broken {kind} {target} (outside the repository)")
                continue
            if not dest.exists():
                problems.append(f"{rel}:{lineno}: broken {kind} {target} ({_rel(dest, repo)} does not exist)")
                continue
        else:
            dest = path
        if check_anchors and anchor and dest.is_file() and dest.suffix.lower() == ".md":
            if dest not in known:
                known[dest] = anchors(dest)
            if unquote(anchor).lower() not in known[dest]:
                problems.append(f"{rel}:{lineno}: broken {kind} {target} (no heading #{anchor} in {_rel(dest, repo)})")
    return problems


def doc_files(repo: Path = REPO) -> list[Path]:
    """README.md, docs/**/*.md and examples/**/*.md."""
    files = [repo / "README.md"] if (repo / "README.md").is_file() else []
    for folder in ("docs", "examples"):
        files += sorted((repo / folder).rglob("*.md"))
    return files
