"""What every command of the CLI shares: how an error a user can act on is printed."""

from __future__ import annotations

import sys

import click

from xdg_filter.errors import XdgFilterError, clip_words
from xdg_filter.launch import from_environment


def fail(err: XdgFilterError) -> None:
    """Print ``xdg-filter: error: ...`` (naming the rank under torchrun) and exit with its code."""
    try:
        who = from_environment().who
    except XdgFilterError:  # torchrun's variables are what is wrong
        who = "xdg-filter"
    click.echo(f"{who}: error: {clip_words(str(err))}", err=True)  # a 5,000-character name
    sys.exit(int(err.code))
