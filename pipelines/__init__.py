"""cddrive's library: data layers, the synthetic world and NAVSIM's metrics. No Typer, no print()."""
