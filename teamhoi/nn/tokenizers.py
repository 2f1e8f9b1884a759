"""Token encoders of the TeamHOI policy and critic (spec 7).

Each observation part is turned into one 64-d token by its own MLP (hidden 256, 128, ReLU):
self (P -> 64), object (201 -> 64), goal (3 -> 64, scaled by the goal multiplier, spec 4/9)
and teammate (9 -> 64, one MLP shared by every teammate token). A learnable 64-d "action"
token is the slot the head reads (spec 7).

ReLU follows every hidden layer; `final_relu` (spec 7: the reference, whose rl_games MLP builds
an activation after every layer) puts one after the last (token) layer too, otherwise that
layer is linear and tokens can take either sign before the first residual LayerNorm.
`zero_biases` (spec 7: the reference) starts every tokeniser bias at 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from teamhoi.constants import GOAL_DIM, OBJECT_DIM, TEAMMATE_DIM

TOKEN_DIM = 64
TOKENIZER_HIDDEN: tuple[int, ...] = (256, 128)  # spec 7


class RowwiseSequential(nn.Sequential):
    """`nn.Sequential` of row-wise layers run on its input's rows as one 2-D (rows,
    features) tensor; the output gets the input's leading shape back.

    Why: a Linear of a contiguous 3-D input returns a VIEW of its 2-D product, and an
    in-place ReLU on a view makes autograd rebase the view's history (CopySlices): its
    backward zero-fills a buffer of the whole activation, clones it and copies it three more
    times. On the 2-D product itself the in-place ReLU costs no copy. The products are the
    same `addmm` calls (aten::linear folds a contiguous 3-D input to this 2-D view), so the
    values are bit-identical; the parameter names are nn.Sequential's (checkpoints load)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            return super().forward(x)
        y = super().forward(x.reshape(-1, x.shape[-1]))
        return y.view(*x.shape[:-1], y.shape[-1])


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, final_activation: bool = False) -> RowwiseSequential:
    """Linear layers in_dim -> hidden... -> out_dim with ReLU between them (and after the
    last one when `final_activation`). The ReLUs work in place on their Linear's output
    (which nothing else reads): one activation tensor less per layer; `RowwiseSequential`
    keeps that output a tensor of its own for inputs of any rank."""
    if in_dim <= 0 or out_dim <= 0:
        raise ValueError(f"mlp: in_dim and out_dim must be positive, got {in_dim}, {out_dim}")
    layers: list[nn.Module] = []
    dims = [in_dim, *hidden, out_dim]
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or final_activation:
            layers.append(nn.ReLU(inplace=True))
    return RowwiseSequential(*layers)


class Tokenizers(nn.Module):
    """All token encoders of one network (actor or critic; each has its own, spec 7).

    forward(proprio (B, P), object (B, 201), goal (B, 3), teammates (B, M, 9)) ->
    (agent_tokens (B, 4, 64) ordered [action, self, object, goal], teammate_tokens (B, M, 64)).
    `use_teammates=False` (CooHOI*, spec 11) builds no teammate encoder and returns None.
    With `teammate_mask` (B, M) bool ("mask" padding, spec 7: padded tokens are never
    attended) only the real teammates are encoded; padded slots get zero tokens.
    """

    def __init__(
        self,
        proprio_dim: int,
        object_dim: int = OBJECT_DIM,
        goal_dim: int = GOAL_DIM,
        teammate_dim: int = TEAMMATE_DIM,
        token_dim: int = TOKEN_DIM,
        hidden: Sequence[int] = TOKENIZER_HIDDEN,
        use_teammates: bool = True,
        final_relu: bool = False,
        zero_biases: bool = False,
    ):
        super().__init__()
        self.token_dim = token_dim
        self.self_mlp = mlp(proprio_dim, hidden, token_dim, final_relu)
        self.object_mlp = mlp(object_dim, hidden, token_dim, final_relu)
        self.goal_mlp = mlp(goal_dim, hidden, token_dim, final_relu)
        self.teammate_mlp = mlp(teammate_dim, hidden, token_dim, final_relu) if use_teammates else None
        if zero_biases:
            for m in self.modules():
                if isinstance(m, nn.Linear):
                    nn.init.zeros_(m.bias)
        # The learnable action token; small init like a learned embedding.
        self.action_token = nn.Parameter(torch.randn(token_dim) * 0.02)

    def forward(
        self,
        proprio: torch.Tensor,
        object: torch.Tensor,
        goal: torch.Tensor,
        teammates: torch.Tensor | None,
        goal_multiplier: float = 1.0,
        teammate_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        B = proprio.shape[0]
        action = self.action_token.expand(B, -1)
        goal_tok = self.goal_mlp(goal) * goal_multiplier  # spec 4/7: the goal TOKEN is scaled
        agent = torch.stack([action, self.self_mlp(proprio), self.object_mlp(object), goal_tok], dim=1)
        if self.teammate_mlp is None or teammates is None:
            return agent, None
        if teammate_mask is None:
            return agent, self.teammate_mlp(teammates)
        tokens = agent.new_zeros(*teammates.shape[:2], self.token_dim)
        tokens[teammate_mask] = self.teammate_mlp(teammates[teammate_mask])
        return agent, tokens
