"""The alternating self / cross-attention backbone of TeamHOI (spec 7) and its CooHOI*
variant (spec 11).

Layers: S, C, S, C, S, C with d = 64, 2 heads, feed-forward 512, ReLU, post-norm residual
blocks, no dropout, no positional embedding:

    x = LayerNorm(x + Attention(x, kv))
    x = LayerNorm(x + FFN(x))

S attends over the observer's 4 agent tokens; C uses the 4 agent tokens as queries and the
teammate tokens as keys/values. Without positional embeddings both are invariant to the
order of the teammate tokens, which is what lets one policy serve any team size.

Teammate padding (spec 7), chosen by `teammate_padding`:
- "mask": padded teammate tokens are excluded with a key-padding mask. An agent with no real
  teammate (n = 1) skips its cross-attention blocks entirely (output = input), computed
  without producing NaN (a row with every key masked would make softmax 0/0).
- "zero": the reference's choice: teammate observations are zero-padded up to the configured
  maximum and the padded tokens ARE attended (no mask).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from teamhoi.nn.network_config import TEAMMATE_PADDINGS
from teamhoi.nn.tokenizers import mlp

TeammatePadding = Literal["mask", "zero"]


class MultiHeadAttention(nn.Module):
    """Scaled dot-product multi-head attention with q / k / v / out projections.

    The projections are separate parameters (`q`, `k`, `v`, `out`: the checkpoint layout),
    applied as ONE product per input: self-attention (kv is query) projects q, k and v with
    their weights concatenated, cross-attention projects k and v together. One (rows, 64) x
    (64, 192) product instead of three (64, 64) ones: fewer, wider GEMMs, one bias pass and
    one bias gradient, the same values up to float rounding. The attention itself is
    `torch.nn.functional.scaled_dot_product_attention` (a fused kernel)."""

    def __init__(self, dim: int, heads: int, torch_mha_init: bool = False):
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"MultiHeadAttention: dim {dim} must be divisible by heads {heads}")
        self.dim, self.heads = dim, heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        if torch_mha_init:
            self.reset_like_multihead_attention()

    @torch.no_grad()
    def reset_like_multihead_attention(self) -> None:
        """The initial values `torch.nn.MultiheadAttention` gives its projections (the
        reference's attention layers, spec 7): Xavier-uniform over the stacked (3 dim, dim)
        q / k / v weight (bound sqrt(6 / (4 dim))), q / k / v biases 0, the output
        projection's weight torch's Linear default and its bias 0."""
        stacked = torch.empty(3 * self.dim, self.dim)
        nn.init.xavier_uniform_(stacked)
        for i, lin in enumerate((self.q, self.k, self.v)):
            lin.weight.copy_(stacked[i * self.dim : (i + 1) * self.dim])
            nn.init.zeros_(lin.bias)
        nn.init.zeros_(self.out.bias)

    def _split(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, D) -> (B, H, L, D/H)
        B, L, _ = x.shape
        return x.view(B, L, self.heads, self.dim // self.heads).transpose(1, 2)

    def _project(self, query: torch.Tensor, kv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if kv is query:
            w = torch.cat([self.q.weight, self.k.weight, self.v.weight])
            b = torch.cat([self.q.bias, self.k.bias, self.v.bias])
            return F.linear(query, w, b).chunk(3, dim=-1)
        w = torch.cat([self.k.weight, self.v.weight])
        b = torch.cat([self.k.bias, self.v.bias])
        k, v = F.linear(kv, w, b).chunk(2, dim=-1)
        return self.q(query), k, v

    def forward(self, query: torch.Tensor, kv: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        """query (B, Lq, D), kv (B, Lk, D), key_valid (B, Lk) bool (True = attend) or None.
        Every row of key_valid must have at least one True (the caller guarantees it)."""
        q, k, v = (self._split(t) for t in self._project(query, kv))
        mask = None if key_valid is None else key_valid[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        B, H, L, Dh = y.shape
        return self.out(y.transpose(1, 2).reshape(B, L, H * Dh))


class AttentionBlock(nn.Module):
    """One post-norm transformer layer: attention sub-block then feed-forward sub-block."""

    def __init__(self, dim: int, heads: int, ffn_dim: int, torch_mha_init: bool = False):
        super().__init__()
        self.attn = MultiHeadAttention(dim, heads, torch_mha_init)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = mlp(dim, (ffn_dim,), dim)  # Linear, in-place ReLU, Linear (RowwiseSequential)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, kv: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm1(x + self.attn(x, kv, key_valid))
        return self.norm2(x + self.ffn(x))


class TeamBackbone(nn.Module):
    """`layers` = ("S", "C", ...) with "S" self-attention over the agent tokens and "C"
    cross-attention to the teammate tokens. TeamHOI: S C S C S C. CooHOI* (spec 11): six S.

    forward(agent (B, 4, D), teammates (B, M, D) or None, teammate_mask (B, M) bool or None)
    -> (B, 4, D).
    """

    def __init__(
        self,
        layers: tuple[str, ...] = ("S", "C", "S", "C", "S", "C"),
        dim: int = 64,
        heads: int = 2,
        ffn_dim: int = 512,
        teammate_padding: str = "zero",
        torch_mha_init: bool = False,
    ):
        """`torch_mha_init`: projections initialised as torch.nn.MultiheadAttention's (the
        reference, `MultiHeadAttention.reset_like_multihead_attention`); False: nn.Linear's."""
        super().__init__()
        bad = [kind for kind in layers if kind not in ("S", "C")]
        if bad:
            raise ValueError(f"TeamBackbone.layers: entries must be 'S' or 'C', got {bad}")
        if teammate_padding not in TEAMMATE_PADDINGS:
            raise ValueError(f"teammate_padding must be one of {list(TEAMMATE_PADDINGS)}, got {teammate_padding!r}")
        self.kinds = tuple(layers)
        self.teammate_padding = teammate_padding
        self.blocks = nn.ModuleList(AttentionBlock(dim, heads, ffn_dim, torch_mha_init) for _ in layers)

    @property
    def uses_teammates(self) -> bool:
        return "C" in self.kinds

    def forward(
        self,
        agent: torch.Tensor,
        teammates: torch.Tensor | None = None,
        teammate_mask: torch.Tensor | None = None,
        first_token_only: bool = False,
    ) -> torch.Tensor:
        """(B, 4, D), or (B, 1, D) with `first_token_only`: only the action token's output,
        which is all the heads read (spec 7). Then the LAST block computes its query, output
        projection, norms and feed-forward for token 0 alone: the other tokens' outputs of
        the last layer feed nothing, and every row of a post-norm block depends only on its
        own query row (the keys / values still come from every token), so the result is
        the same as slicing the full output. It saves about a fifth of the small mover
        network's update (measured with `teamhoi bench mover-formation`'s preset)."""
        x = agent
        cross_ctx = self._cross_context(teammates, teammate_mask) if self.uses_teammates else None
        last = len(self.blocks) - 1
        if first_token_only and cross_ctx is None:
            # with the cross blocks skipped, the last block that runs is the last S block
            last = max((i for i, kind in enumerate(self.kinds) if kind == "S"), default=-1)
        for i, (kind, block) in enumerate(zip(self.kinds, self.blocks)):
            query = x[:, :1] if first_token_only and i == last else x
            if kind == "S":
                x = block(query, x)
            elif cross_ctx is not None:
                kv, key_valid, has_any = cross_ctx
                y = block(query, kv, key_valid)
                # Agents without any real teammate skip the block (mask mode only).
                x = y if has_any is None else torch.where(has_any[:, None, None], y, query)
            # else: no teammate tokens at all in this batch (M = 0): cross blocks are skipped.
        return x[:, :1] if first_token_only else x

    def _cross_context(self, teammates, teammate_mask):
        """(kv, key_valid, has_any) for the cross blocks, or None when they are skipped."""
        if teammates is None or teammates.shape[1] == 0:
            return None
        if self.teammate_padding == "zero":
            return teammates, None, None  # padded tokens are attended (the reference's choice)
        if teammate_mask is None:
            raise ValueError("teammate_padding='mask' needs teammate_mask (B, M) bool")
        has_any = teammate_mask.any(dim=1)
        # Rows with every key masked would give softmax(-inf...) = NaN; let them attend to
        # their (padding) keys and discard the result with `has_any` above.
        key_valid = teammate_mask | ~has_any[:, None]
        return teammates, key_valid, has_any
