"""LIBERO's temporal transformer: pre-norm blocks over ``T x tokens`` with a causal-in-time mask."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["SinusoidalPositionEncoding", "TemporalTransformer", "temporal_mask"]


class SinusoidalPositionEncoding(nn.Module):
    """``[sin(t w), cos(t w)]`` with ``w_k = 1 / 10^(2k / d)`` (LIBERO's ``inv_freq_factor=10``)."""

    inv_freq: torch.Tensor

    def __init__(self, size: int, inv_freq_factor: float = 10.0) -> None:
        super().__init__()
        channels = int(math.ceil(size / 2) * 2)
        inv_freq = 1.0 / (inv_freq_factor ** (torch.arange(0, channels, 2).float() / channels))
        self.register_buffer("inv_freq", inv_freq, persistent=False)
        self.size = size

    def forward(self, seq_len: int) -> torch.Tensor:
        pos = torch.arange(seq_len, device=self.inv_freq.device, dtype=self.inv_freq.dtype)
        arg = pos[:, None] * self.inv_freq[None, :]
        return torch.cat((arg.sin(), arg.cos()), dim=-1)[:, : self.size]


def temporal_mask(seq_len: int, tokens: int, device: torch.device | None = None) -> torch.Tensor:
    """Bool ``[N, N]`` (``N = seq_len * tokens``): True where attention is allowed.

    Every token sees all tokens of its own and earlier steps.

    Examples:
        >>> temporal_mask(2, 1).tolist()
        [[True, False], [True, True]]
    """
    step = torch.arange(seq_len, device=device).repeat_interleave(tokens)
    return step[None, :] <= step[:, None]


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, head_size: int, mlp: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.head_size = heads, head_size
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * heads * head_size, bias=False)
        self.out = nn.Linear(heads * head_size, dim)
        self.drop = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(mlp, dim),
            nn.Dropout(dropout),
        )
        self.drop_path = dropout

    def _drop_path(self, x: torch.Tensor) -> torch.Tensor:
        # Stochastic depth on the MLP branch, as LIBERO's TransformerDecoder does.
        if not self.training or self.drop_path <= 0:
            return x
        keep = 1 - self.drop_path
        shape = (x.shape[0],) + (1,) * (x.dim() - 1)
        return x * x.new_empty(shape).bernoulli_(keep) / keep

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, self.head_size)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + self.drop(self.out(att.transpose(1, 2).reshape(b, n, -1)))
        return x + self._drop_path(self.mlp(self.norm2(x)))


class TemporalTransformer(nn.Module):
    """``[B, T, M, E]`` tokens -> ``[B, T, M, E]``, causal over ``T``."""

    def __init__(
        self, dim: int, layers: int, heads: int, head_size: int, mlp: int, dropout: float
    ) -> None:
        super().__init__()
        self.position = SinusoidalPositionEncoding(dim)
        self.layers = nn.ModuleList(
            [_Block(dim, heads, head_size, mlp, dropout) for _ in range(layers)]
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, t, m, e = tokens.shape
        x = tokens + self.position(t)[None, :, None, :]
        mask = temporal_mask(t, m, device=x.device)
        x = x.reshape(b, t * m, e)
        for layer in self.layers:
            x = layer(x, mask)
        return x.reshape(b, t, m, e)
