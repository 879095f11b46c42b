"""The XDG scorer: candidate pairs + the image folder -> p(match) from the XDG classifier.

The work is done by ``xdg_filter.engine``: each image is decoded once per run in a background
thread pool and its backbone prefix is computed once and reused by all its pairs, which run in
batches in graph-locality order. Scores are persisted as they are produced in a score store
beside the database (``database.db.xdg-scores.sqlite``), so an interrupted run resumes where it
stopped; a changed image or model rescores exactly what it changes. A missing or unreadable
image stops the run with an error naming the file, or, with ``skip_unreadable``, leaves its
pairs unscored with the reason -- never a substitute image or a shifted score.
"""

from __future__ import annotations

import sqlite3
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tqdm import tqdm

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.engine.engine import PairEngine
from xdg_filter.engine.loader import FolderImages
from xdg_filter.engine.score_store import (
    ScoreStore,
    file_fingerprint,
    model_fingerprint,
    store_path_for,
)
from xdg_filter.engine.threads import set_compute_threads
from xdg_filter.errors import ImageError, UsageError, WeightsError
from xdg_filter.model.precision import precision_name, resolve_dtype
from xdg_filter.model.preprocess import DEFAULT_RESOLUTION, check_resolution, load_image
from xdg_filter.model.xdg import XDGClassifier, resolve_device
from xdg_filter.scorers.base import PairScores, ScoringInputs
from xdg_filter.weights import find_weights, how_to_get_weights, resolve_weights


class XDGScorer:
    name = "xdg"
    per_pair = True  # each pair scored on its own: the work splits across workers

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "auto",
        dtype: str = "auto",
        batch_size: int | None = None,
        resolution: int = DEFAULT_RESOLUTION,
        skip_unreadable: bool = False,
        model: XDGClassifier | None = None,
        cache_mem: int | None = None,
        score_cache: bool | str | Path = True,
        compile: bool | None = None,
        workers: int = 4,
    ):
        """``model``: an already built classifier (then ``weights`` is not read; it is copied,
        not modified). ``batch_size``: pairs per forward, by default from free memory;
        ``cache_mem``: prefix-cache bytes (default: ``engine.batching.default_cache_mem``);
        ``score_cache``: True for the store beside the database, a path, or False for none;
        ``compile``: torch.compile the per-pair blocks (True), never (False), or when it pays
        (None: ``PairEngine``'s rule, bf16 on a CPU for many pairs); ``workers``: image decode
        threads."""
        try:
            self.resolution = check_resolution(resolution)
            self.device = resolve_device(device) if model is None else model.mean.device
            self.dtype = dtype
            self.precision = precision_name(resolve_dtype(self.device, dtype))
        except ValueError as err:
            raise UsageError(str(err)) from None
        if batch_size is not None and batch_size < 1:
            raise UsageError(f"batch size must be at least 1, not {batch_size}")
        if cache_mem is not None and cache_mem < 0:
            raise UsageError(f"cache memory must be >= 0 bytes, not {cache_mem}")
        self.batch_size = batch_size
        self.cache_mem = cache_mem
        self.score_cache = score_cache
        self.compile = compile
        self.workers = workers
        self.skip_unreadable = skip_unreadable
        self.location = None if model is not None else resolve_weights(weights)
        self._model = model
        self._engine: PairEngine | None = None
        self._model_fingerprint: str | None = None
        where = f"{self.location.path} from {self.location.source}" if self.location else "model"
        self.note = f"{where}, {self.device}, {self.resolution}px, {self.precision}"
        # What ran, for the report's JSON (``scorer_details``).
        self.details: dict[str, object] = {
            "device": str(self.device),
            "dtype_requested": dtype,
            "precision": self.precision,
            "resolution": self.resolution,
        }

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
            dtype=options.dtype,
            batch_size=options.batch_size,
            resolution=options.resolution,
            skip_unreadable=options.skip_unreadable,
            cache_mem=options.cache_mem,
            score_cache=False if options.no_score_cache else options.score_cache or True,
            compile=options.compile,
            workers=options.decode_workers or 4,
        )

    @property
    def model(self) -> XDGClassifier:
        if self._model is None:
            self._model = XDGClassifier.from_checkpoint(
                self.location.path, device=self.device, dtype=self.dtype
            )
        return self._model

    @property
    def engine(self) -> PairEngine:
        if self._engine is None:
            model = self.model
            # A score depends on the precision it was computed in: part of the store's key.
            precision = f"{self.device.type}:{self.precision}"
            self._model_fingerprint = model_fingerprint(model, precision)
            if self.device.type == "cpu":
                self.details["threads"] = set_compute_threads()
            self._engine = PairEngine(
                model,
                batch_size=self.batch_size,
                cache_mem=self.cache_mem,
                dtype=self.dtype,
                compile=self.compile,
                copy_model=self.location is None,  # a model we loaded ourselves is ours to merge
            )
        return self._engine

    def score(self, inputs: ScoringInputs) -> PairScores:
        if inputs.images is None:
            raise ImageError("the xdg scorer reads the images: pass the image folder (--images)")
        engine = self.engine
        scores = PairScores(p_match={})
        todo, store, fingerprints = list(inputs.candidates), None, {}
        if self.score_cache and todo:
            fingerprints = self._fingerprints(todo, inputs.images, scores)
            todo = [c for c in todo if c.pair_id not in scores.unscored]
            store = self._open_store(inputs.database)
        if store is not None:
            store.forget_changed_images(fingerprints)
            found = store.lookup(((c.name1, c.name2) for c in todo), fingerprints)
            scores.p_match.update(
                (c.pair_id, found[c.name1, c.name2]) for c in todo if (c.name1, c.name2) in found
            )
            todo = [c for c in todo if c.pair_id not in scores.p_match]
        by_id = {c.pair_id: c for c in todo}
        pairs = [(c.pair_id, c.name1, c.name2) for c in todo]
        images = FolderImages(inputs.images, self.resolution, self.workers, decode=load_image)
        progress = PairProgress(len(pairs))
        try:
            for outcomes in engine.score(pairs, images, self.skip_unreadable):
                produced = []
                for outcome in outcomes:
                    if outcome.error is not None:
                        scores.unscored[outcome.key] = outcome.error
                    else:
                        scores.p_match[outcome.key] = outcome.p_match
                        pair = by_id[outcome.key]
                        produced.append((pair.name1, pair.name2, outcome.p_match))
                if store is not None and produced:
                    store.add(produced, fingerprints)
                progress.update(len(outcomes))
        finally:
            progress.close()
            self.details["pairs_per_second"] = progress.rate()
            self.details["compile"] = engine.compile_state
            images.close()
            if store is not None:
                store.close()
        return scores

    def _fingerprints(
        self, candidates: Sequence[CandidatePair], folder: Path, scores: PairScores
    ) -> dict[str, str]:
        """Each image's content fingerprint; pairs of a missing image go to ``scores.unscored``
        under ``skip_unreadable`` (else its ImageError is raised)."""
        names = list(dict.fromkeys(n for c in candidates for n in (c.name1, c.name2)))

        def fingerprint(name: str) -> str | ImageError:
            try:
                return file_fingerprint(folder / name)
            except ImageError as err:
                return err

        with ThreadPoolExecutor(max(1, self.workers)) as pool:
            results = dict(zip(names, pool.map(fingerprint, names), strict=True))
        failed = {name: r for name, r in results.items() if isinstance(r, ImageError)}
        if failed and not self.skip_unreadable:
            raise next(iter(failed.values()))
        for c in candidates:
            reasons = [str(failed[n]) for n in dict.fromkeys((c.name1, c.name2)) if n in failed]
            if reasons:
                scores.unscored[c.pair_id] = "; ".join(reasons)
        return {name: r for name, r in results.items() if name not in failed}

    def _open_store(self, database: Path) -> ScoreStore | None:
        path = store_path_for(database) if self.score_cache is True else Path(self.score_cache)
        try:
            return ScoreStore(path, self._model_fingerprint, self.resolution)
        except (sqlite3.Error, OSError) as err:  # a read-only folder: score without resuming
            self.note += f"; score store {path} unusable ({err}), scores not kept"
            return None


class PairProgress:
    """Pairs scored, pairs/s and the ETA: a tqdm bar on a terminal; elsewhere (a log file of
    an overnight run) one line on stderr every ``every`` seconds."""

    def __init__(self, total: int, every: float = 60.0):
        self.total, self.done, self.every = total, 0, every
        self.start = self._last_line = time.perf_counter()
        self.bar = None
        if sys.stderr.isatty() and total:
            # smoothing 0.05: the ETA follows a long window (a batch that computes new image
            # prefixes takes longer than one that reuses them).
            self.bar = tqdm(
                total=total, desc="xdg", unit="pair", smoothing=0.05, dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} pairs "
                "[{elapsed}<{remaining} ETA, {rate_fmt}]",
            )  # fmt: skip

    def update(self, pairs: int) -> None:
        self.done += pairs
        if self.bar is not None:
            self.bar.update(pairs)
        elif time.perf_counter() - self._last_line >= self.every and self.done < self.total:
            self._last_line = time.perf_counter()
            rate = self.rate()
            eta = (self.total - self.done) / rate if rate else float("inf")
            print(
                f"xdg: {self.done}/{self.total} pairs, {rate:.2f} pairs/s, ETA {_hms(eta)}",
                file=sys.stderr,
                flush=True,
            )

    def rate(self) -> float:
        """Pairs per second so far."""
        elapsed = time.perf_counter() - self.start
        return round(self.done / elapsed, 3) if elapsed > 0 else 0.0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _hms(seconds: float) -> str:
    if seconds == float("inf"):
        return "?"
    minutes, secs = divmod(int(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"
