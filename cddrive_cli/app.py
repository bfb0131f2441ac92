"""The `cddrive` Typer app: one small module per command, composed here.

Pattern for a command module `cddrive_cli/cmd_<name>.py`:

    app = typer.Typer()

    @app.command("<name>")
    @handle_errors                      # from cddrive_cli.console: CddriveError -> message + exit 2
    def run(...flags...):               # flags -> frozen config (pipelines.core.config.layer_config)
        ...                             # -> one stage function -> render (console.out / render_table)
"""
from __future__ import annotations

import importlib
import inspect

import typer
from rich.markup import escape
from typer.models import ParameterInfo

from .console import setup_logging

#: command name -> module; each module defines `app = typer.Typer()` with one `@app.command(name)`.
COMMANDS = {
    "synth": "cddrive_cli.cmd_synth",
    "extract": "cddrive_cli.cmd_extract",
    "build-vocab": "cddrive_cli.cmd_build_vocab",
    "cache-metrics": "cddrive_cli.cmd_cache_metrics",
    "cache-features": "cddrive_cli.cmd_cache_features",
    "score": "cddrive_cli.cmd_score",
    "pipeline": "cddrive_cli.cmd_pipeline",
    "train": "cddrive_cli.cmd_train",
    "eval": "cddrive_cli.cmd_eval",
    "ablate": "cddrive_cli.cmd_ablate",
    "plot": "cddrive_cli.cmd_plot",
}

app = typer.Typer(name="cddrive", help="CdDrive on NAVSIM: data, vocabularies, metrics, training, evaluation.",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging on stderr.")) -> None:
    setup_logging(verbose)


for _name, _module in COMMANDS.items():
    try:
        _mod = importlib.import_module(_module)
    except ModuleNotFoundError as exc:  # a command under construction must not break the others
        if exc.name != _module:
            raise
        continue
    app.add_typer(_mod.app)  # merged: each module registers its command under its own name


def escape_help_markup(root: typer.Typer) -> None:
    """Typer renders help with rich markup, which would swallow bracketed words ("[default 20]", "[extract]",
    "[v2]"); escape every command's and option's help text once, so `--help` shows the text as written."""
    seen: set[int] = set()
    commands = list(root.registered_commands)
    for group in root.registered_groups:
        commands += group.typer_instance.registered_commands
    for cmd in commands:
        if cmd.callback is None:
            continue
        doc = cmd.help if cmd.help is not None else inspect.getdoc(cmd.callback)
        if doc is not None and id(cmd) not in seen:
            cmd.help = escape(doc)
            seen.add(id(cmd))
        for param in inspect.signature(cmd.callback).parameters.values():
            info = param.default
            if isinstance(info, ParameterInfo) and info.help and id(info) not in seen:
                info.help = escape(info.help)
                seen.add(id(info))


escape_help_markup(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
