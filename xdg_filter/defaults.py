"""The defaults every command and module shares, each in one place (no torch, no COLMAP)."""

from __future__ import annotations

from pathlib import Path

DEFAULT_THRESHOLD = 0.8  # tau: a pair is removed iff p(match) < tau (the paper's setting)
DEFAULT_MIN_INLIERS = 15  # IncrementalPipelineOptions.min_num_matches: the mapper ignores fewer
DEFAULT_LOCK_TIMEOUT = 5.0  # seconds to wait for another process's write lock
DEFAULT_RESOLUTION = 560  # the released XDG inference config: 560 x 560 = 40 x 40 patches


def score_store_path(database: str | Path) -> Path:
    """Where the XDG scorer keeps its resumable scores by default: beside the database."""
    database = Path(database)
    return database.with_name(database.name + ".xdg-scores.sqlite")


# The weight-free default maps the database once to judge it (the conflict scorer); above this
# many images in the candidate pairs that first mapping costs hours on a CPU, so ``--scorer auto``
# takes the geometric scorer (graph only) and says so; ``--scorer conflict`` forces the mapping.
CONFLICT_MAX_IMAGES = 1000

# ``--compile`` left to auto: the XDG engine compiles its pair pass (torch.compile, inductor)
# on a CPU running bf16 when a run has at least this many pairs and a C++ compiler is found.
# Measured (README, engine): compiling costs about half a minute per batch shape and then
# saves a third to a half of the bf16 time per pair at 560 px; 300 pairs pay it back with room.
COMPILE_MIN_PAIRS = 300
