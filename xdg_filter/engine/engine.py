"""The pair engine: XDG p(match) for many pairs, computing each image's prefix once.

What the plain ``XDGClassifier.predict`` path computes per pair, and what the engine does:

- blocks 0 .. alt_start-1 for 4 view-images (2 images x 2 orders): the engine runs them once
  per image, and block alt_start once per (image, role), then keeps them in a ``PrefixCache``
  (for DA3-Base at 504 x 504 that removes 190 of the 1217 GFLOP of a pair in both orders,
  more when an image has many pairs; notes/da3-backbone.md §4);
- the last block for every token: only its camera tokens are read, so it runs queries,
  attention output and MLP for token 0 of each view (``Block.forward_queries``);
- LoRA as two extra low-rank matmuls per linear: merged into the weights once, at load;
- one pair per call: the engine runs ``batch_size`` pairs x 2 orders per forward, in an order
  that keeps graph neighbours together (``Schedule``), so an image's prefix is used by all its
  pairs while cached.

In fp32 the probabilities equal ``predict``'s to within 1e-5 (GEMM batch-shape round-off only;
the benchmark measured max |dp| <= 2e-7 on random weights).

Reduced precision (bf16, or fp16 on CUDA before Ampere), one code path for the CPU and CUDA:
the backbone's matmul weights (every Linear, the patch-embedding Conv2d) are cast once, here,
and the backbone runs under autocast, which then casts only activations -- autocast keeps no
cast cache under inference_mode, so with fp32 weights it would re-cast all 86 M of them on
every call. GEMMs and SDPA run in bf16; LayerNorm, RoPE, LayerScale and the residual stream
(and so the prefix cache) stay fp32, as under the reference's autocast: a bf16 residual stream
ran 25 % faster but, on a head fitted to separate the demo's pairs, gave 4x the median |dp| of
this set-up and flipped 3 of 45 decisions instead of 1 (README, "bf16 on the CPU"). The fusion
MLP and head (under 1 % of the FLOPs) run in fp32 on fp32 camera tokens in every precision.
"""

from __future__ import annotations

import copy
import os
import shutil
import warnings
from collections.abc import Hashable, Iterator, Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from xdg_filter.defaults import COMPILE_MIN_PAIRS
from xdg_filter.engine.batching import auto_batch_size, default_cache_mem
from xdg_filter.engine.loader import ImageSource
from xdg_filter.engine.prefix_cache import PrefixCache
from xdg_filter.engine.schedule import Schedule
from xdg_filter.errors import ImageError
from xdg_filter.model.da3 import BlockState
from xdg_filter.model.lora import merge_lora
from xdg_filter.model.precision import resolve_dtype
from xdg_filter.model.xdg import MATCH_CLASS, XDGClassifier


class PairOutcome(NamedTuple):
    """One pair's result: ``p_match``, or ``error`` (an unreadable image) when skipped."""

    key: Hashable
    p_match: float | None
    error: str | None = None


class PairEngine:
    def __init__(
        self,
        model: XDGClassifier,
        batch_size: int | None = None,
        cache_mem: int | None = None,
        dtype: str | torch.dtype | None = None,
        compile: bool | None = False,
        copy_model: bool = True,
    ):
        """``model`` is copied (unless ``copy_model`` is False) and its LoRA merged.

        ``batch_size``: pairs per forward (both orders run together), by default from free
        memory; ``cache_mem``: prefix-cache budget in bytes, by default ``default_cache_mem``;
        ``dtype``: 'auto', 'fp32', 'bf16', 'fp16' or a torch dtype (``resolve_dtype``; default:
        the model's ``inference_dtype``); ``compile``: run the per-pair blocks through
        ``torch.compile`` (True), never (False), or when it pays (None: a CPU in bf16, at
        least ``COMPILE_MIN_PAIRS`` pairs in a call of :meth:`score`, a C++ compiler on the
        PATH for inductor). Should compiling fail, the engine warns and runs eagerly; what it
        did is in ``compile_state``.
        """
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch size must be at least 1, not {batch_size}")
        self.device = model.mean.device
        self.dtype = resolve_dtype(self.device, model.inference_dtype if dtype is None else dtype)
        self.model = copy.deepcopy(model) if copy_model else model
        merge_lora(self.model)  # in fp32, before any cast
        self.model.eval().requires_grad_(False)
        self.da3 = self.model.da3
        self.amp = None if self.dtype == torch.float32 else self.dtype  # the autocast dtype
        if self.amp is not None:
            for module in self.da3.modules():
                if isinstance(module, (nn.Linear, nn.Conv2d)):
                    module.to(self.amp)
        config = self.da3.config
        self.first_pair_block = config.alt_start + 1
        self.last_block = max(config.out_layers)
        if not all(self.da3.is_global(i) for i in config.out_layers):
            raise ValueError("the engine reads camera tokens at global blocks only")
        if self.device.type == "cuda" and self.dtype != torch.float32:
            # TF32 for what autocast leaves in fp32, as the reference runs; an explicit fp32
            # request keeps full fp32 matmuls.
            torch.set_float32_matmul_precision("high")
        self.batch_size = batch_size
        self.cache_mem = default_cache_mem(self.device) if cache_mem is None else int(cache_mem)
        self.compile = compile
        self.compile_state = "off"  # "off", "compiled", "eager: <why>" after a score call
        self._compiled = None
        self._compile_failed = False  # once failed, this engine stays eager
        self._pair_probabilities = self._uncompiled_pair_probabilities
        self.cache: PrefixCache | None = None  # the last run's, for its statistics

    def batch_size_for(self, resolution: int) -> int:
        patches = (resolution // self.da3.config.patch_size) ** 2
        if self.batch_size is not None:
            return self.batch_size
        return auto_batch_size(self.device, 1 + patches, self.da3.config.embed_dim, self.cache_mem)

    def score(
        self,
        pairs: Sequence[tuple[Hashable, str, str]],
        images: ImageSource,
        skip_unreadable: bool = False,
    ) -> Iterator[list[PairOutcome]]:
        """Outcomes, one list per forward pass, for ``pairs`` = (key, image_a, image_b).

        ``images`` gives each image's preprocessed pixels; an unreadable one raises its
        ImageError, or with ``skip_unreadable`` makes its pairs outcomes with an ``error``.
        """
        failed: dict[str, str] = {}
        self._choose_compile(len(pairs))
        schedule = Schedule([(a, b) for _, a, b in pairs], self.batch_size_for(images.resolution))
        images.plan(schedule.first_need_order())
        self.cache = cache = PrefixCache(self.cache_mem, schedule.next_use)
        for step, batch in enumerate(schedule.batches):
            todo = [pairs[i] for i in batch]
            new: dict[str, np.ndarray] = {}
            for name in dict.fromkeys(n for _, a, b in todo for n in (a, b)):
                if name in cache or name in failed:
                    continue
                try:
                    new[name] = images.get(name)
                except ImageError as err:
                    if not skip_unreadable:
                        raise
                    failed[name] = str(err)
            outcomes = []
            for key, a, b in todo:
                if a in failed or b in failed:
                    reason = "; ".join(failed[n] for n in dict.fromkeys((a, b)) if n in failed)
                    outcomes.append(PairOutcome(key, None, reason))
            todo = [pair for pair in todo if pair[1] not in failed and pair[2] not in failed]
            if todo:
                p_match = self._score_batch(todo, new, cache)
                outcomes += [PairOutcome(k, p) for (k, _, _), p in zip(todo, p_match, strict=True)]
                cache.settle(step)
            yield outcomes

    def _score_batch(self, todo, new: dict[str, np.ndarray], cache: PrefixCache) -> list[float]:
        with torch.inference_mode(), self._autocast():
            if new:
                role_tokens = self.role_tokens(self._upload(list(new.values())))
                for name, tokens in zip(new, role_tokens, strict=True):
                    cache.put(name, tokens)
            names = list(dict.fromkeys(n for _, a, b in todo for n in (a, b)))
            slot = {name: i for i, name in enumerate(names)}
            tokens = torch.stack([cache.get(name) for name in names])
            index_a = torch.tensor([slot[a] for _, a, _ in todo], device=self.device)
            index_b = torch.tensor([slot[b] for _, _, b in todo], device=self.device)
            try:
                return self._pair_probabilities(tokens, index_a, index_b).tolist()
            except Exception as err:  # inductor's failures have no common class
                if self._pair_probabilities is self._uncompiled_pair_probabilities:
                    raise
                first_line = (str(err).strip().splitlines() or [""])[0][:200]
                self.compile_state = (
                    f"eager: torch.compile failed ({type(err).__name__}: {first_line})"
                )
                warnings.warn(f"{self.compile_state}; scoring continues eagerly", stacklevel=2)
                self._compile_failed = True
                self._pair_probabilities = self._uncompiled_pair_probabilities
                return self._pair_probabilities(tokens, index_a, index_b).tolist()

    def _choose_compile(self, num_pairs: int) -> None:
        """Compiled or eager pair pass for a call of :meth:`score` (see ``compile``)."""
        if self._compile_failed:
            return  # compile_state already says why
        wanted, why = self.compile, ""
        if wanted is None:
            wanted, why = _compile_pays(self.device, self.amp, num_pairs)
        if not wanted:
            self.compile_state = "off" if self.compile is False else f"eager: {why}"
            self._pair_probabilities = self._uncompiled_pair_probabilities
            return
        if self._compiled is None:
            self._compiled = torch.compile(self._uncompiled_pair_probabilities)
        self.compile_state = "compiled"
        self._pair_probabilities = self._compiled

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=self.amp, enabled=self.amp is not None)

    def _upload(self, pixels: list[np.ndarray]) -> Tensor:
        """(R, R, 3) uint8 images -> (M, 3, R, R) uint8 on the device."""
        return self._host_batch(pixels).to(self.device, non_blocking=True).permute(0, 3, 1, 2)

    def _host_batch(self, pixels: list[np.ndarray]) -> Tensor:
        """The images stacked on the host, in pinned memory for a CUDA device (which makes the
        copy asynchronous)."""
        host = torch.from_numpy(np.stack(pixels))
        return host.pin_memory() if self.device.type == "cuda" else host

    def role_tokens(self, images: Tensor) -> Tensor:
        """images (M, 3, R, R) uint8 or [0, 1] -> (M, 2, N, C) fp32 tokens after block
        alt_start, with view role 0 (reference camera token) and 1 (other view)."""
        images = images.float() / 255 if images.dtype == torch.uint8 else images.float()
        images = (images - self.model.mean) / self.model.std
        alt_start = self.da3.config.alt_start
        state = self.da3.run_blocks(self.da3.embed(images[:, None]), alt_start)
        # As a two-view group, view 0 gets the reference token and view 1 the other one; the
        # block is local, so the two copies never see each other.
        both_roles = BlockState(state.tokens.expand(-1, 2, -1, -1), state.grid, alt_start)
        return self.da3.run_blocks(both_roles, alt_start + 1).tokens.float()

    def camera_tokens(self, tokens: Tensor, index_a: Tensor, index_b: Tensor) -> list[Tensor]:
        """tokens (U, 2, N, C) from ``role_tokens``; pairs (index_a[i], index_b[i]) -> per stage
        (2P, 2, C_e), rows as ``XDGClassifier.camera_tokens``: [:P] order a, b; [P:] b, a."""
        forward = torch.stack((tokens[index_a, 0], tokens[index_b, 1]), dim=1)
        reverse = torch.stack((tokens[index_b, 0], tokens[index_a, 1]), dim=1)
        x = torch.cat((forward, reverse))  # (2P, 2, N, C)
        state = BlockState(x, _grid(x.shape[2]), self.first_pair_block, x, {})
        state = self.da3.run_blocks(state, self.last_block)
        cameras = dict(state.camera_tokens)
        cameras[self.last_block] = self._last_camera_tokens(state)
        return [cameras[i] for i in self.da3.config.out_layers]

    def _uncompiled_pair_probabilities(self, tokens: Tensor, index_a, index_b) -> Tensor:
        """(P,) p(match) of the pairs (index_a[i], index_b[i]) of ``tokens``."""
        stages = [stage.float() for stage in self.camera_tokens(tokens, index_a, index_b)]
        with torch.autocast(self.device.type, enabled=False):  # the head in fp32 always
            logits = self.model.classifier(self.model.fuse(stages))
        return logits.float().softmax(dim=-1)[:, MATCH_CLASS]

    def _last_camera_tokens(self, state: BlockState) -> Tensor:
        """The last (global) block for token 0 of each view only -> (B, S, 2C)."""
        batch, views, n, dim = state.tokens.shape
        _, global_positions = self.da3.rope_positions(state.grid, views, state.tokens.device)
        queries = torch.arange(views, device=state.tokens.device) * n
        block = self.da3.blocks[self.last_block]
        flat = state.tokens.reshape(batch, views * n, dim)
        token0 = block.forward_queries(flat, global_positions, queries)
        return torch.cat((state.local_tokens[:, :, 0], token0), dim=-1)


def _compile_pays(device: torch.device, amp: torch.dtype | None, num_pairs: int):
    """(compile?, why) for ``compile=None``: only where it was measured to pay."""
    if device.type != "cpu" or amp != torch.bfloat16:
        return False, "auto compiles bf16 on the CPU only (measured there)"
    if num_pairs < COMPILE_MIN_PAIRS:
        return False, f"{num_pairs} pairs, fewer than the {COMPILE_MIN_PAIRS} that repay compiling"
    compilers = (os.environ.get("CXX"), "g++", "c++", "clang++")
    if not any(c and shutil.which(c) for c in compilers):
        return False, "no C++ compiler on the PATH (inductor needs one on the CPU)"
    return True, ""


def _grid(tokens: int) -> tuple[int, int]:
    """The square patch grid of 1 + h*w tokens (the XDG preprocessing is always square)."""
    side = round((tokens - 1) ** 0.5)
    if side * side != tokens - 1:
        raise ValueError(f"{tokens} tokens are not 1 + a square patch grid")
    return side, side
