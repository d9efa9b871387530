"""LIBERO's GMM action head: an MLP trunk, then means (tanh), softplus std and mode logits."""

from __future__ import annotations

import torch
import torch.distributions as D
import torch.nn.functional as F
from torch import nn

__all__ = ["GMMHead"]


class GMMHead(nn.Module):
    """Features ``[..., E]`` -> a ``MixtureSameFamily`` of ``modes`` diagonal Gaussians.

    Args:
        input_size: feature width.
        action_dim: action width.
        hidden: trunk width (LIBERO: 1024).
        layers: hidden layers of the trunk (LIBERO: 2).
        modes: mixture components (LIBERO: 5).
        min_std: floor added to the softplus std (LIBERO: 1e-4).
    """

    def __init__(
        self,
        input_size: int,
        action_dim: int,
        *,
        hidden: int = 1024,
        layers: int = 2,
        modes: int = 5,
        min_std: float = 1e-4,
    ) -> None:
        super().__init__()
        self.modes, self.action_dim, self.min_std = modes, action_dim, min_std
        sizes = [input_size] + [hidden] * layers
        trunk: list[nn.Module] = []
        for i in range(layers):
            trunk += [nn.Linear(sizes[i], sizes[i + 1]), nn.ReLU()]
        trunk.append(nn.Linear(sizes[-1], hidden))
        self.trunk = nn.Sequential(*trunk)
        self.mean = nn.Linear(hidden, action_dim * modes)
        self.logstd = nn.Linear(hidden, action_dim * modes)
        self.logits = nn.Linear(hidden, modes)

    def forward(self, x: torch.Tensor) -> D.MixtureSameFamily:
        h = self.trunk(x)
        shape = (*x.shape[:-1], self.modes, self.action_dim)
        means = torch.tanh(self.mean(h)).view(shape)
        stds = F.softplus(self.logstd(h)).view(shape) + self.min_std
        comp = D.Independent(D.Normal(means, stds), 1)
        return D.MixtureSameFamily(D.Categorical(logits=self.logits(h)), comp)

    @staticmethod
    def sample_low_noise(dist: D.MixtureSameFamily) -> torch.Tensor:
        """A mode drawn by its weight, then that mode's mean (robomimic's ``low_noise_eval``)."""
        idx = dist.mixture_distribution.sample()
        means = dist.component_distribution.mean  # [..., modes, A]
        index = idx[..., None, None].expand(*idx.shape, 1, means.shape[-1])
        return means.gather(-2, index).squeeze(-2)

    @staticmethod
    def nll(
        dist: D.MixtureSameFamily, actions: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Mean negative log-likelihood of ``actions`` (over ``mask`` steps when given)."""
        nll = -dist.log_prob(actions)
        if mask is None:
            return nll.mean()
        m = mask.to(nll.dtype)
        return (nll * m).sum() / m.sum().clamp_min(1.0)
