"""Image sources for the engine: decoded, preprocessed (R, R, 3) uint8 pixels by image name.

``FolderImages`` decodes ahead of the compute in a thread pool (PIL releases the GIL while it
decodes and resamples), in the order the schedule first needs the images, holding at most
``lookahead`` decoded images that the engine has not yet taken. The engine asks for an image
only when its prefix is not cached, so an image is decoded once per run unless the prefix cache
is too small to keep it until its last pair (then it is decoded again, never substituted).
The decoding threads run at a lower priority than the compute threads
(``threads.lower_thread_priority``).
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Protocol

import numpy as np

from xdg_filter.engine.threads import lower_thread_priority
from xdg_filter.model.preprocess import load_image


class ImageSource(Protocol):
    resolution: int  # every image is resolution x resolution

    def plan(self, names: Iterable[str]) -> None:
        """The order in which images will first be asked for (a hint for prefetching)."""

    def get(self, name: str) -> np.ndarray:
        """(R, R, 3) uint8 RGB, or an ImageError naming the file."""

    def close(self) -> None: ...


class MemoryImages:
    """Already decoded images (benchmarks, tests)."""

    def __init__(self, images: Mapping[str, np.ndarray]):
        self.images = images
        self.resolution = next(iter(images.values())).shape[0] if images else 0

    def plan(self, names: Iterable[str]) -> None:
        pass

    def get(self, name: str) -> np.ndarray:
        return self.images[name]

    def close(self) -> None:
        pass


class FolderImages:
    def __init__(
        self,
        folder: str | Path,
        resolution: int,
        workers: int = 4,
        lookahead: int = 32,
        decode: Callable[[Path, int], np.ndarray] = load_image,
    ):
        """``decode(path, resolution)``: the preprocessing (``load_image`` unless replaced)."""
        self.folder = Path(folder)
        self.resolution = resolution
        self.decode = decode
        self.lookahead = max(1, lookahead)
        self._pool = ThreadPoolExecutor(
            max(1, workers), thread_name_prefix="xdg-decode", initializer=lower_thread_priority
        )
        self._queue: deque[str] = deque()
        self._pending: dict[str, Future] = {}

    def plan(self, names: Iterable[str]) -> None:
        self._queue.extend(names)
        self._top_up()

    def get(self, name: str) -> np.ndarray:
        future = self._pending.pop(name, None)
        if future is None:  # not planned, or asked for again after a cache eviction
            with contextlib.suppress(ValueError):
                self._queue.remove(name)
            future = self._submit(name)
        self._top_up()
        return future.result()  # re-raises the worker's ImageError here, in the caller

    def close(self) -> None:
        self._queue.clear()
        for future in self._pending.values():
            future.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True)

    def __enter__(self) -> FolderImages:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _submit(self, name: str) -> Future:
        return self._pool.submit(self.decode, self.folder / name, self.resolution)

    def _top_up(self) -> None:
        while self._queue and len(self._pending) < self.lookahead:
            name = self._queue.popleft()
            if name not in self._pending:
                self._pending[name] = self._submit(name)
