"""``python -m xdg_filter`` (also what torchrun launches)."""

from xdg_filter.console import main

main()
