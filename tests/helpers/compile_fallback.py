"""Run as ``python -m helpers.compile_fallback`` with a C++ compiler that fails (``CXX``) and a
cold inductor cache: a compiled engine must warn, fall back to eager and give the eager scores.
Its own process, because inductor reads ``CXX`` once, at import."""

from __future__ import annotations

import warnings

import numpy as np

from helpers.random_models import random_xdg
from xdg_filter.engine import MemoryImages, PairEngine


def main() -> None:
    rng = np.random.default_rng(0)
    pixels = {f"{i}.png": rng.integers(0, 256, (56, 56, 3), dtype=np.uint8) for i in range(3)}
    pairs = [(0, "0.png", "1.png"), (1, "1.png", "2.png")]
    model = random_xdg(0)

    def run(engine):
        return {o.key: o.p_match for b in engine.score(pairs, MemoryImages(pixels)) for o in b}

    eager = run(PairEngine(model, batch_size=2))
    engine = PairEngine(model, batch_size=2, compile=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compiled = run(engine)
    assert compiled == eager, (compiled, eager)
    assert engine.compile_state.startswith("eager: torch.compile failed"), engine.compile_state
    assert any("scoring continues eagerly" in str(w.message) for w in caught)
    print("fell back:", engine.compile_state)


if __name__ == "__main__":
    main()
