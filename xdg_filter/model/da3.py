"""The Depth Anything 3 (DA3) multi-view backbone, in pure torch.

A DINOv2 ViT whose later blocks alternate per-view ("local") and cross-view ("global") attention
(DA3, ByteDance-Seed/Depth-Anything-3 @2c21ea8, ``model/dinov2/vision_transformer.py``):

- tokens are ``[cls, patches]`` plus a learned absolute position embedding, bicubically
  interpolated from its 37 x 37 pre-training grid to the input's patch grid;
- from block ``alt_start`` on, odd blocks attend over all views of a group, even blocks per view,
  and every block has q/k LayerNorm and 2D RoPE;
- just before block ``alt_start``, token 0 of every view is replaced by a learned camera token
  (one for the reference view 0, one shared by the others);
- at every output layer (all global blocks) the camera token is token 0 of the last local
  block's output concatenated with the global block's output, unnormalised: 2 x embed_dim wide.

Module and parameter names mirror the official ``DinoVisionTransformer`` so that its state dict
(and XDG's, which nests it) loads by name. The patch-token features the official model also
returns are not computed: XDG uses only the camera tokens.

Two-view groups never trigger the official reference-view reordering (it needs >= 3 views), so
it is not implemented; groups of more than two views are refused rather than silently differing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class DA3Config:
    """One DA3 backbone size (the ``net`` section of the official ``da3-*.yaml``)."""

    name: str
    embed_dim: int
    depth: int
    num_heads: int
    alt_start: int  # first block with camera token, qk-norm, RoPE and local/global alternation
    out_layers: tuple[int, ...]
    patch_size: int = 14
    pretrain_grid: int = 37  # the pos-embed was learned at 518 = 37 x 14 pixels
    mlp_ratio: int = 4
    rope_frequency: float = 100.0
    interpolate_offset: float = 0.1  # DINOv2's historical kludge, kept for bit parity

    @property
    def camera_token_dim(self) -> int:
        """Width of a per-stage camera token: local and global halves concatenated."""
        return 2 * self.embed_dim


DA3_CONFIGS: dict[str, DA3Config] = {
    "small": DA3Config("small", 384, 12, 6, alt_start=4, out_layers=(5, 7, 9, 11)),
    "base": DA3Config("base", 768, 12, 12, alt_start=4, out_layers=(5, 7, 9, 11)),
    "large": DA3Config("large", 1024, 24, 16, alt_start=8, out_layers=(11, 15, 19, 23)),
}


class RotaryPositionEmbedding2D(nn.Module):
    """2D RoPE: the first half of each head rotates with the row, the second with the column.

    Each half uses rotate-half 1D RoPE (``cat(-x2, x1)``). Angles are computed in fp32, cast to
    the token dtype, and only then passed to cos/sin, exactly as the official module does.

    Computed as ``x * cos + swap(x) * signed_sin`` over the whole head at once: ``swap`` flips
    the two quarters of each half, and ``signed_sin`` carries the rotation's minus sign, so the
    result is bit for bit the official ``cat``-of-halves form (negation and a product's sign
    are exact) in three elementwise kernels and one copy instead of about fifteen. The gathered
    tables depend only on the positions, the head size and the dtype: they are kept for the
    last few position sets (every block of a forward shares two of them).
    """

    _kept = 8  # position sets kept: local and global for a few grids

    def __init__(self, frequency: float = 100.0):
        super().__init__()
        self.frequency = frequency
        self._gathered: dict = {}

    def _tables(self, dim: int, max_position: int, like: Tensor) -> tuple[Tensor, Tensor]:
        exponents = torch.arange(0, dim, 2, device=like.device).float() / dim
        inv_freq = 1.0 / (self.frequency**exponents)
        positions = torch.arange(max_position, device=like.device, dtype=inv_freq.dtype)
        angles = (positions[:, None] * inv_freq[None, :]).to(like.dtype)
        angles = torch.cat((angles, angles), dim=-1)
        return angles.cos().to(like.dtype), angles.sin().to(like.dtype)

    def _head_tables(self, positions: Tensor, head_dim: int, like: Tensor):
        """cos and signed sin over a whole head, (B or 1, 1, N, head_dim), for ``positions``."""
        if torch.compiler.is_compiling():
            # Traced: no host sync and no Python cache. A table row depends only on its
            # position, so a table as long as the token count (positions never exceed it)
            # gives the same rows as one cut at positions.max() + 1.
            return self._gather(positions, head_dim, like, positions.shape[-2] + 1)
        key = (positions.cpu().numpy().tobytes(), tuple(positions.shape), head_dim, like.dtype)
        # Tables made under inference_mode cannot enter autograd: kept apart from the others.
        key += (like.device, torch.is_inference_mode_enabled())
        if key not in self._gathered:
            if len(self._gathered) >= self._kept:
                self._gathered.pop(next(iter(self._gathered)))
            self._gathered[key] = self._gather(positions, head_dim, like, int(positions.max()) + 1)
        return self._gathered[key]

    def _gather(self, positions: Tensor, head_dim: int, like: Tensor, length: int):
        half = head_dim // 2
        cos, sin = self._tables(half, length, like)
        sign = torch.ones(half, dtype=like.dtype, device=like.device)
        sign[: half // 2] = -1
        rows, cols = positions[..., 0], positions[..., 1]
        full_cos = torch.cat((F.embedding(rows, cos), F.embedding(cols, cos)), dim=-1)
        full_sin = torch.cat((F.embedding(rows, sin) * sign, F.embedding(cols, sin) * sign), -1)
        return full_cos[:, None], full_sin[:, None]

    def forward(self, tokens: Tensor, positions: Tensor) -> Tensor:
        """tokens (B, heads, N, head_dim), positions (B or 1, N, 2) integer (y, x)."""
        cos, signed_sin = self._head_tables(positions, tokens.shape[-1], tokens)
        quarter = tokens.shape[-1] // 4
        swapped = tokens.unflatten(-1, (2, 2, quarter)).flip(-2).flatten(-3)
        return tokens * cos + swapped * signed_sin


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool, rope: RotaryPositionEmbedding2D):
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        # nn.LayerNorm's default eps (1e-5) here, unlike the blocks' 1e-6 norms: as upstream.
        self.q_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: Tensor, positions: Tensor | None) -> Tensor:
        """x (B, N, C) -> (B, N, C); positions (1, N, 2) or None for no RoPE."""
        batch, n, dim = x.shape
        qkv = self.qkv(x).reshape(batch, n, 3, self.num_heads, dim // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and positions is not None:
            q, k = self.rope(q, positions), self.rope(k, positions)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(batch, n, dim))

    def forward_queries(self, x: Tensor, positions: Tensor | None, queries: Tensor) -> Tensor:
        """The attention output at the tokens ``queries`` only: x (B, N, C) -> (B, Q, C).

        Keys and values still come from every token; only the query rows of the fused qkv
        weight, the attention and ``proj`` are restricted to the Q selected tokens.
        """
        batch, n, dim = x.shape
        heads, head_dim = self.num_heads, dim // self.num_heads
        if isinstance(self.qkv, nn.Linear):
            weight, bias = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, queries], weight[:dim], None if bias is None else bias[:dim])
            kv = F.linear(x, weight[dim:], None if bias is None else bias[dim:])
        else:  # a wrapped linear (unmerged LoRA) has no weight to slice: compute, then slice
            q, kv = self.qkv(x[:, queries])[..., :dim], self.qkv(x)[..., dim:]
        q = q.reshape(batch, len(queries), heads, head_dim).transpose(1, 2)
        k, v = kv.reshape(batch, n, 2, heads, head_dim).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and positions is not None:
            q, k = self.rope(q, positions[:, queries]), self.rope(k, positions)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(batch, len(queries), dim))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale: x += ls1 * attn(norm1 x); x += ls2 * mlp(.)."""

    def __init__(self, config: DA3Config, index: int, rope: RotaryPositionEmbedding2D):
        super().__init__()
        dim = config.embed_dim
        late = index >= config.alt_start
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, config.num_heads, qk_norm=late, rope=rope if late else None)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, config.mlp_ratio * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x: Tensor, positions: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), positions))
        return x + self.ls2(self.mlp(self.norm2(x)))

    def forward_queries(self, x: Tensor, positions: Tensor | None, queries: Tensor) -> Tensor:
        """``forward(x, positions)[:, queries]`` without computing the other tokens' outputs:
        what a last block costs when only its camera tokens are read."""
        x_queries = x[:, queries] + self.ls1(
            self.attn.forward_queries(self.norm1(x), positions, queries)
        )
        return x_queries + self.ls2(self.mlp(self.norm2(x_queries)))


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: Tensor) -> Tensor:
        """images (B, 3, H, W) -> patch tokens (B, H/14 * W/14, C) in raster order."""
        return self.proj(images).flatten(2).transpose(1, 2)


@dataclass
class BlockState:
    """The residual stream between block ranges, so a caller can run blocks piecewise.

    ``tokens`` (B, S, N, C) is the output of the last block run; ``local_tokens`` that of the last
    local block (needed for the concatenated camera token); ``camera_tokens`` maps each output
    layer run so far to its (B, S, 2C) camera token.
    """

    tokens: Tensor
    grid: tuple[int, int]
    next_block: int = 0
    local_tokens: Tensor | None = None
    camera_tokens: dict[int, Tensor] | None = None


class DA3Backbone(nn.Module):
    """DA3's ``DinoVisionTransformer``: images (B, S, 3, H, W) -> camera tokens per out layer."""

    def __init__(self, config: DA3Config | str = "base"):
        super().__init__()
        self.config = config = DA3_CONFIGS[config] if isinstance(config, str) else config
        dim = config.embed_dim
        self.patch_embed = PatchEmbed(config.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.camera_token = nn.Parameter(torch.randn(1, 2, dim))  # [reference, other views]
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + config.pretrain_grid**2, dim))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.rope = RotaryPositionEmbedding2D(config.rope_frequency)
        self.blocks = nn.ModuleList(Block(config, i, self.rope) for i in range(config.depth))
        # Only the (unused here) patch features are normalised; kept so checkpoints load strictly.
        self.norm = nn.LayerNorm(dim)

    def is_global(self, index: int) -> bool:
        """Blocks alt_start, alt_start + 1, ...: odd ones attend across the views of a group."""
        return index >= self.config.alt_start and index % 2 == 1

    def interpolate_pos_embed(self, grid: tuple[int, int], dtype: torch.dtype) -> Tensor:
        """The (1, 1 + h*w, C) position embedding for an h x w patch grid (rows = image height).

        Bicubic, by ``scale_factor`` with DINOv2's +0.1 offset (not by ``size``) and in fp32, to
        match upstream bit for bit. Upstream calls its arguments ``(w, h)`` but passes
        ``(H, W)``, so it is correct for non-square inputs; XDG's vendored copy renamed the
        unpacking and kept the call, transposing the grid for H != W. We follow upstream DA3.
        """
        rows, cols = grid
        size = self.config.pretrain_grid
        if rows == cols == size:  # upstream skips interpolation only at exactly 518 x 518
            return self.pos_embed.to(dtype)
        pos_embed = self.pos_embed.float()
        patch_pos = pos_embed[:, 1:].reshape(1, size, size, -1).permute(0, 3, 1, 2)
        offset = self.config.interpolate_offset
        scale = ((rows + offset) / size, (cols + offset) / size)
        patch_pos = F.interpolate(patch_pos, scale_factor=scale, mode="bicubic", antialias=False)
        if patch_pos.shape[-2:] != (rows, cols):
            raise ValueError(f"pos-embed interpolated to {tuple(patch_pos.shape[-2:])}, not {grid}")
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
        return torch.cat((pos_embed[:, :1], patch_pos), dim=1).to(dtype)

    def embed(self, images: Tensor) -> BlockState:
        """images (B, S, 3, H, W), ImageNet-normalised -> the state before block 0."""
        batch, views, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise ValueError(f"image size {height}x{width} is not a multiple of {patch}")
        x = self.patch_embed(images.flatten(0, 1))
        x = torch.cat((self.cls_token.expand(x.shape[0], -1, -1), x), dim=1)
        grid = (height // patch, width // patch)
        x = x + self.interpolate_pos_embed(grid, x.dtype)
        return BlockState(x.unflatten(0, (batch, views)), grid, camera_tokens={})

    def rope_positions(self, grid: tuple[int, int], views: int, device) -> tuple[Tensor, Tensor]:
        """(y, x) RoPE positions, (1, N, 2) for local and (1, S*N, 2) for global attention.

        Local: patch (r, c) sits at (r + 1, c + 1) and token 0 at (0, 0). Global: every patch
        sits at (1, 1), so cross-view attention carries no relative patch position at all.
        """
        rows, cols = grid
        patches = torch.cartesian_prod(torch.arange(rows), torch.arange(cols))
        token0 = torch.zeros(1, 2, dtype=patches.dtype)
        local = torch.cat((token0, patches + 1))[None]
        flat = torch.cat((token0, torch.ones_like(patches))).repeat(views, 1)[None]
        return local.to(device), flat.to(device)

    def run_blocks(self, state: BlockState, end: int | None = None) -> BlockState:
        """Run blocks [state.next_block, end) and return the new state (the input is untouched).

        Blocks before ``alt_start`` see each view alone and know nothing of its role, so their
        output depends only on the image: a caller may run them once per image and reuse them.
        """
        end = self.config.depth if end is None else end
        x, local_x = state.tokens, state.local_tokens
        batch, views, n, dim = x.shape
        if views > 2:
            raise ValueError("DA3 reorders views for groups of 3 or more; only pairs are supported")
        local_pos, global_pos = self.rope_positions(state.grid, views, x.device)
        cameras = dict(state.camera_tokens or {})
        for i in range(state.next_block, end):
            block = self.blocks[i]
            if i == self.config.alt_start:
                # The learned camera tokens replace the cls slot: view 0 is the reference view.
                roles = torch.cat(
                    (self.camera_token[:, :1], self.camera_token[:, 1:].expand(-1, views - 1, -1)),
                    dim=1,
                ).to(x.dtype)
                x = torch.cat((roles.expand(batch, -1, -1)[:, :, None], x[:, :, 1:]), dim=2)
            # Blocks before alt_start have no RoPE and ignore the positions.
            if self.is_global(i):
                x = block(x.reshape(batch, views * n, dim), global_pos)
                x = x.reshape(batch, views, n, dim)
            else:
                x = block(x.reshape(batch * views, n, dim), local_pos)
                x = local_x = x.reshape(batch, views, n, dim)
            if i in self.config.out_layers:
                cameras[i] = torch.cat((local_x[:, :, 0], x[:, :, 0]), dim=-1)
        return BlockState(x, state.grid, end, local_x, cameras)

    def forward(self, images: Tensor) -> list[Tensor]:
        """images (B, S<=2, 3, H, W) normalised -> one (B, S, 2C) camera token per out layer."""
        state = self.run_blocks(self.embed(images))
        return [state.camera_tokens[i] for i in self.config.out_layers]


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
