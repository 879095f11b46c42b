"""``python -m xdg_filter`` (also what torchrun launches)."""

from xdg_filter.cli import run_cli

run_cli()
