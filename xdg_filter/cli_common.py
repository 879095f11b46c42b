"""What every command of the CLI shares: how an error a user can act on is printed."""

from __future__ import annotations

import os
import sys

import click

from xdg_filter.errors import XdgFilterError


def fail(err: XdgFilterError) -> None:
    """Print ``xdg-filter: error: ...`` (naming the rank under torchrun) and exit with its code."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    who = (
        f"xdg-filter (rank {os.environ.get('RANK', '?')} of {world})" if world > 1 else "xdg-filter"
    )
    click.echo(f"{who}: error: {err}", err=True)
    sys.exit(int(err.code))
