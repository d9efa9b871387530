"""The per-camera image encoder: a ResNet-18 trunk cut after ``layer2``, FiLM, spatial softmax.

LIBERO's ``ResnetEncoder(remove_layer_num=4, language_fusion="film")``: stem
(7x7/2 conv, BN, ReLU, 3x3/2 max-pool), two BasicBlocks at width ``w1`` and two at
``w2`` (the first strided, with a projection shortcut), a FiLM modulation after every
block from the task embedding (``h = (1 + gamma) * h + beta``), then a spatial-softmax
keypoint layer (``out // 2`` keypoints) and a linear projection to ``out``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BasicBlock", "SpatialProjection", "FiLMResNetEncoder"]


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return F.relu(h + self.downsample(x))


class SpatialProjection(nn.Module):
    """Spatial softmax over ``num_kp = out // 2`` keypoint maps, then a linear layer."""

    pos_x: torch.Tensor
    pos_y: torch.Tensor

    def __init__(self, in_ch: int, height: int, width: int, out_dim: int) -> None:
        super().__init__()
        self.num_kp = out_dim // 2
        self.keypoints = nn.Conv2d(in_ch, self.num_kp, kernel_size=1)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij"
        )
        self.register_buffer("pos_x", xs.reshape(1, 1, -1), persistent=False)
        self.register_buffer("pos_y", ys.reshape(1, 1, -1), persistent=False)
        self.projection = nn.Linear(2 * self.num_kp, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.keypoints(x).flatten(2)  # [N, K, HW]
        attn = torch.softmax(h, dim=-1)
        kx = (attn * self.pos_x).sum(-1)
        ky = (attn * self.pos_y).sum(-1)
        return self.projection(torch.cat((kx, ky), dim=-1))


class FiLMResNetEncoder(nn.Module):
    """Image ``[N, 3, H, W]`` (float, [0, 1]) + task embedding ``[N, L]`` -> ``[N, out]``.

    Args:
        image_size: input side (square images).
        out_dim: output width (the transformer's ``embed_size``).
        language_dim: width of the FiLM conditioning vector.
        widths: channels of the two stages (ResNet-18: 64, 128).
    """

    def __init__(
        self,
        image_size: int,
        out_dim: int,
        language_dim: int,
        widths: tuple[int, int] = (64, 128),
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        w1, w2 = widths
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w1, 7, 2, 3, bias=False),
            nn.BatchNorm2d(w1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        self.blocks = nn.ModuleList(
            [BasicBlock(w1, w1), BasicBlock(w1, w1), BasicBlock(w1, w2, 2), BasicBlock(w2, w2)]
        )
        self.film = nn.ModuleList(
            [nn.Linear(language_dim, 2 * c) for c in (w1, w1, w2, w2)]
        )
        with torch.no_grad():
            probe = torch.zeros(1, in_channels, image_size, image_size)
            h = self.stem(probe)
            for block in self.blocks:
                h = block(h)
        self.projection = SpatialProjection(h.shape[1], h.shape[2], h.shape[3], out_dim)

    def forward(self, x: torch.Tensor, lang: torch.Tensor | None = None) -> torch.Tensor:
        h = self.stem(x)
        for block, film in zip(self.blocks, self.film, strict=True):
            h = block(h)
            if lang is not None:
                beta, gamma = film(lang).unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)
                h = (1 + gamma) * h + beta
        return self.projection(h)
