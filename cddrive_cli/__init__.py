"""cddrive's command line: thin Typer commands over the pipelines and vocab libraries."""
