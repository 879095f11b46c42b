"""The XDG scorer: candidate pairs + the image folder -> p(match) from the XDG classifier.

Each image is decoded and preprocessed once per run, kept (as uint8) only while some pair still
needs it, and pairs are scored in batches. A missing or unreadable image stops the run with an
error naming the file, or, with ``skip_unreadable``, leaves its pairs unscored with the reason --
never a substitute image or a shifted score.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.errors import ExitCode, ImageError, WeightsError, XdgFilterError
from xdg_filter.model.preprocess import DEFAULT_RESOLUTION, check_resolution, load_image
from xdg_filter.model.weights import find_weights, how_to_get_weights, resolve_weights
from xdg_filter.model.xdg import XDGClassifier, autocast_dtype, resolve_device
from xdg_filter.scorers.base import PairScores, ScoringInputs


class XDGScorer:
    name = "xdg"

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "auto",
        dtype: str = "auto",
        batch_size: int | None = None,
        resolution: int = DEFAULT_RESOLUTION,
        skip_unreadable: bool = False,
        model: XDGClassifier | None = None,
    ):
        """``model``: an already built classifier (then ``weights`` is not read)."""
        try:
            self.resolution = check_resolution(resolution)
            self.device = resolve_device(device) if model is None else model.mean.device
            self.dtype = dtype
            autocast_dtype(self.device, dtype)
        except ValueError as err:
            raise XdgFilterError(str(err), ExitCode.USAGE) from None
        if batch_size is not None and batch_size < 1:
            raise XdgFilterError(f"batch size must be at least 1, not {batch_size}", ExitCode.USAGE)
        # 16 pairs per forward pass is the reference's inference batch; the CPU gains nothing.
        self.batch_size = batch_size or (16 if self.device.type == "cuda" else 2)
        self.skip_unreadable = skip_unreadable
        self.location = None if model is not None else resolve_weights(weights)
        self._model = model
        where = f"{self.location.path} from {self.location.source}" if self.location else "model"
        self.note = f"{where}, {self.device}, {self.resolution}px"

    @classmethod
    def from_options(cls, options, required: bool = True) -> XDGScorer:
        """From the CLI's ScorerOptions. ``required`` is False for ``--scorer auto``."""
        if not required and find_weights(options.weights) is None:
            raise WeightsError(
                "--scorer auto: no --scores files were given and no XDG weights were found.\n"
                + how_to_get_weights()
            )
        return cls(
            weights=options.weights,
            device=options.device,
            dtype=getattr(options, "dtype", None) or options.extra.get("dtype", "auto"),
            batch_size=options.batch_size,
            resolution=options.resolution,
            skip_unreadable=options.skip_unreadable,
        )

    @property
    def model(self) -> XDGClassifier:
        if self._model is None:
            self._model = XDGClassifier.from_checkpoint(
                self.location.path, device=self.device, dtype=self.dtype
            )
        return self._model

    def score(self, inputs: ScoringInputs) -> PairScores:
        if inputs.images is None:
            raise ImageError("the xdg scorer reads the images: pass the image folder (--images)")
        scores = PairScores(p_match={})
        batch: list[tuple[CandidatePair, np.ndarray, np.ndarray]] = []
        for pair, image1, image2 in self._decoded_pairs(inputs.candidates, inputs.images, scores):
            batch.append((pair, image1, image2))
            if len(batch) == self.batch_size:
                self._score_batch(batch, scores)
                batch = []
        if batch:
            self._score_batch(batch, scores)
        return scores

    def _decoded_pairs(
        self, candidates: Sequence[CandidatePair], folder: Path, scores: PairScores
    ) -> Iterator[tuple[CandidatePair, np.ndarray, np.ndarray]]:
        """Candidates with both images decoded; each image decoded once and dropped after its
        last pair. Pairs with an unreadable image go to ``scores.unscored`` (or raise)."""
        pending = Counter(name for pair in candidates for name in (pair.name1, pair.name2))
        decoded: dict[str, np.ndarray] = {}
        failed: dict[str, str] = {}
        for pair in candidates:
            for name in (pair.name1, pair.name2):
                if name not in decoded and name not in failed:
                    try:
                        decoded[name] = load_image(folder / name, self.resolution)
                    except ImageError as err:
                        if not self.skip_unreadable:
                            raise
                        failed[name] = str(err)
            bad = [failed[name] for name in (pair.name1, pair.name2) if name in failed]
            if bad:
                scores.unscored[pair.pair_id] = "; ".join(bad)
            else:
                yield pair, decoded[pair.name1], decoded[pair.name2]
            for name in (pair.name1, pair.name2):
                pending[name] -= 1
                if pending[name] == 0:
                    decoded.pop(name, None)

    def _score_batch(self, batch, scores: PairScores) -> None:
        pixels = np.stack([np.stack((image1, image2)) for _, image1, image2 in batch])
        images = torch.from_numpy(pixels).permute(0, 1, 4, 2, 3)  # (B, 2, 3, R, R) uint8
        p_match = self.model.predict(images)
        for (pair, _, _), p in zip(batch, p_match.tolist(), strict=True):
            scores.p_match[pair.pair_id] = float(p)
