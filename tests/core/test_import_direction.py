"""House rule: imports flow cddrive_cli -> pipelines, vocab; vocab -> pipelines.core/scenes; core imports nothing of ours."""
import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _ours(names):
    return {n for n in names if n.split(".")[0] in ("pipelines", "vocab", "cddrive_cli")}


def test_core_imports_nothing_of_ours():
    for path in (REPO / "pipelines" / "core").rglob("*.py"):
        assert not _ours(_imports(path)), path


def test_library_never_imports_cli():
    for pkg in ("pipelines", "vocab"):
        for path in (REPO / pkg).rglob("*.py"):
            assert not any(n.startswith("cddrive_cli") for n in _imports(path)), path


def test_vocab_uses_only_core_and_scenes():
    for path in (REPO / "vocab").rglob("*.py"):
        for name in _ours(_imports(path)):
            assert name.startswith(("vocab", "pipelines.core", "pipelines.scenes")), (path, name)


def test_pipelines_never_import_vocab():
    for path in (REPO / "pipelines").rglob("*.py"):
        assert not any(n.startswith("vocab") for n in _ours(_imports(path))), path
