"""LIBERO's BCTransformerPolicy as a plain ``nn.Module`` reading our TensorDict batches.

Per step ``t`` of a window the policy builds tokens ``[language, proprio..., camera...]``
(``embed_size`` wide), runs a transformer that is causal over steps, and reads the
action distribution (a GMM) off the language token of each step. Training uses every
step of the window; acting keeps the last ``seq_len`` per-step tokens in a queue, as
LIBERO's ``get_action`` does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.distributions as D
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from knonik_torchrl.policies.augment import color_jitter, random_translate
from knonik_torchrl.policies.config import PolicyConfig, get_policy_config
from knonik_torchrl.policies.gmm import GMMHead
from knonik_torchrl.policies.language import MINILM_DIM, TaskEmbedding
from knonik_torchrl.policies.resnet import FiLMResNetEncoder
from knonik_torchrl.policies.transformer import TemporalTransformer

__all__ = ["BCTransformerPolicy", "preprocess_images"]


def preprocess_images(images: torch.Tensor, size: int | None) -> torch.Tensor:
    """uint8 ``[..., H, W, 3]`` -> float ``[..., 3, size, size]`` in [0, 1].

    The one preprocessing path of training and evaluation. Float input is taken as
    already in [0, 1].
    """
    x = images.movedim(-1, -3)
    x = x.float().div_(255.0) if not x.is_floating_point() else x.float()
    lead, (c, h, w) = x.shape[:-3], x.shape[-3:]
    if size is not None and (h != size or w != size):
        flat = x.reshape(-1, c, h, w)
        mode = "area" if h >= size and w >= size else "bilinear"
        flat = F.interpolate(flat, size=(size, size), mode=mode)
        x = flat.reshape(*lead, c, size, size)
    return x


class BCTransformerPolicy(nn.Module):
    """The BC-Transformer of LIBERO.

    Args:
        config: a :class:`PolicyConfig` or the name of one (``"paper"``, ``"cpu-small"``).

    Keyword Args:
        instructions: task instructions indexed by task id (embedded once for
            ``language="minilm"``; stored for reference otherwise).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = BCTransformerPolicy("cpu-small")
        >>> obs = TensorDict({
        ...     "agentview_rgb": torch.zeros(2, 3, 64, 64, 3, dtype=torch.uint8),
        ...     "eye_in_hand_rgb": torch.zeros(2, 3, 64, 64, 3, dtype=torch.uint8),
        ...     "joint_states": torch.zeros(2, 3, 7), "gripper_states": torch.zeros(2, 3, 2),
        ... }, batch_size=[2, 3])
        >>> policy(obs, torch.zeros(2, dtype=torch.long)).sample().shape
        torch.Size([2, 3, 7])
    """

    def __init__(
        self, config: PolicyConfig | str = "paper", *, instructions: Sequence[str] | None = None
    ) -> None:
        super().__init__()
        cfg = get_policy_config(config) if isinstance(config, str) else config
        if cfg.language == "minilm" and cfg.language_dim != MINILM_DIM:
            cfg = cfg.replace(language_dim=MINILM_DIM)
        self.config = cfg
        self.instructions = list(instructions) if instructions is not None else []
        e = cfg.embed_size
        self.task_embedding = TaskEmbedding(
            cfg.num_tasks, cfg.language_dim, kind=cfg.language, instructions=instructions
        )
        sizes = [cfg.language_dim] + [cfg.language_hidden] * (cfg.language_layers - 1) + [e]
        lang: list[nn.Module] = []
        for i in range(len(sizes) - 1):
            lang.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                lang.append(nn.ReLU())
        self.language_mlp = nn.Sequential(*lang)
        self.proprio = nn.ModuleDict({k: nn.Linear(d, e) for k, d in cfg.proprio_keys})
        side = cfg.image_size or 128
        self.cameras = nn.ModuleDict(
            {
                k: FiLMResNetEncoder(side, e, cfg.language_dim, widths=cfg.resnet_widths)
                for k in cfg.image_keys
            }
        )
        self.transformer = TemporalTransformer(
            e,
            cfg.transformer_layers,
            cfg.transformer_heads,
            cfg.transformer_head_size,
            cfg.transformer_mlp,
            cfg.transformer_dropout,
        )
        self.head = GMMHead(
            e,
            cfg.action_dim,
            hidden=cfg.gmm_hidden,
            layers=cfg.gmm_layers,
            modes=cfg.gmm_modes,
            min_std=cfg.gmm_min_std,
        )
        self._queue: list[torch.Tensor] = []

    # -- encoding -----------------------------------------------------------------
    def _images(self, obs: TensorDictBase, *, augment: bool) -> list[torch.Tensor]:
        cfg = self.config
        imgs = [preprocess_images(obs[k], cfg.image_size) for k in cfg.image_keys]
        if not augment or (cfg.color_jitter <= 0 and cfg.translation <= 0):
            return imgs
        # One draw per sample for every camera and step (LIBERO's DataAugGroup).
        group = torch.stack(imgs, dim=1)  # [B, ncam, T, 3, H, W]
        group = color_jitter(group, cfg.color_jitter, skip_prob=cfg.color_jitter_skip)
        group = random_translate(group, cfg.translation)
        return list(group.unbind(1))

    def spatial_encode(
        self, obs: TensorDictBase, task_id: torch.Tensor, *, augment: bool = False
    ) -> torch.Tensor:
        """Per-step tokens ``[B, T, 1 + n_proprio + n_cameras, E]`` of ``obs`` ``[B, T]``."""
        b, t = obs.batch_size[:2]
        dev = next(self.parameters()).device
        task_vec = self.task_embedding(task_id.to(dev).reshape(b))  # [B, L]
        tokens = [self.language_mlp(task_vec)[:, None, None, :].expand(b, t, 1, -1)]
        for key in self.proprio:
            tokens.append(self.proprio[key](obs[key].to(dev, torch.float32)).unsqueeze(2))
        film = task_vec[:, None, :].expand(b, t, -1).reshape(b * t, -1)
        for key, img in zip(self.cameras, self._images(obs, augment=augment), strict=True):
            img = img.to(dev)
            feat = self.cameras[key](img.reshape(b * t, *img.shape[-3:]), film)
            tokens.append(feat.view(b, t, 1, -1))
        return torch.cat(tokens, dim=2)

    def forward(
        self, obs: TensorDictBase, task_id: torch.Tensor, *, augment: bool = False
    ) -> D.MixtureSameFamily:
        """Action distribution ``[B, T]`` over 7-D actions for a window ``obs [B, T]``."""
        tokens = self.spatial_encode(obs, task_id, augment=augment)
        return self.head(self.transformer(tokens)[:, :, 0])

    def loss(self, batch: TensorDictBase, task_id: torch.Tensor | int) -> torch.Tensor:
        """GMM negative log-likelihood of ``batch["actions"]`` (augmented, masked steps only)."""
        b = batch.batch_size[0]
        tid = torch.as_tensor(task_id, dtype=torch.long)
        if tid.dim() == 0:
            tid = tid.expand(b)
        dist = self(batch["obs"], tid, augment=self.training)
        dev = next(self.parameters()).device
        actions = batch["actions"].to(dev, torch.float32)
        if self.training and self.config.action_noise > 0:
            actions = actions + self.config.action_noise * torch.randn_like(actions)
        mask = batch.get("mask", None)
        return GMMHead.nll(dist, actions, None if mask is None else mask.to(dev))

    # -- acting -------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the step history (call at the start of every rollout)."""
        self._queue = []

    @torch.no_grad()
    def act(self, obs: TensorDictBase, task_id: torch.Tensor | int) -> torch.Tensor:
        """One action ``[B, 7]`` for a single step of observations ``obs [B]``."""
        b = obs.batch_size[0]
        tid = torch.as_tensor(task_id, dtype=torch.long)
        if tid.dim() == 0:
            tid = tid.expand(b)
        step = obs.unsqueeze(1)  # [B, 1]
        self._queue.append(self.spatial_encode(step, tid))
        self._queue = self._queue[-self.config.seq_len :]
        tokens = torch.cat(self._queue, dim=1)
        feat = self.transformer(tokens)[:, -1, 0]
        dist = self.head(feat)
        if self.config.gmm_low_noise_eval:
            return GMMHead.sample_low_noise(dist)
        return dist.sample()
