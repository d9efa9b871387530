"""Image augmentations of LIBERO's BC policies, in plain torch (no torchvision).

Both act on a *group* of image streams of one sample at once, as LIBERO's
``DataAugGroup`` does: every camera and every step of a window gets the same colour
jitter and the same shift, so the window stays temporally consistent.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["color_jitter", "random_translate"]


_RGB2YIQ = torch.tensor(
    [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]]
)
_YIQ2RGB = torch.linalg.inv(_RGB2YIQ)


def _hue_matrix(shift: torch.Tensor) -> torch.Tensor:
    """``[B, 3, 3]`` RGB matrices rotating hue by ``shift`` turns in YIQ space.

    A linear stand-in for torchvision's HSV hue shift: it keeps luma and rotates
    chroma by the same angle, at a fraction of the cost on CPU.
    """
    theta = shift.to(torch.float32) * 2 * torch.pi
    c, s = torch.cos(theta), torch.sin(theta)
    rot = torch.zeros(shift.shape[0], 3, 3)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = c, -s, s, c
    return _YIQ2RGB @ rot @ _RGB2YIQ


def _grayscale(img: torch.Tensor) -> torch.Tensor:
    r, g, b = img.unbind(-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def color_jitter(
    images: torch.Tensor,
    strength: float = 0.3,
    *,
    skip_prob: float = 0.1,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Random brightness, contrast, saturation and hue, one draw per sample.

    Follows torchvision's ``ColorJitter(b, c, s, h)`` as LIBERO configures it
    (``BatchWiseImgColorJitterAug``): factors in ``[1 - x, 1 + x]`` (hue shift in
    ``[-x, x]`` turns, capped at 0.5), and each sample left as is with probability
    ``skip_prob``. For speed on CPU, brightness, saturation and hue (rotated in YIQ
    space instead of HSV) are fused into one 3x3 colour matrix per sample, applied
    before or after contrast in random order, clamping to [0, 1] after each.

    Args:
        images: float in [0, 1], shape ``[B, ..., 3, H, W]``; all leading dims after
            ``B`` (time, cameras) share the sample's draw.
        strength: jitter strength for all four properties (0 disables).
        skip_prob: probability that a sample is not jittered.
        generator: optional torch generator for reproducibility.

    Returns:
        A tensor of the same shape, clamped to [0, 1].
    """
    if strength <= 0:
        return images
    b = images.shape[0]
    dev = images.device
    view = (b,) + (1,) * (images.dim() - 1)

    def uniform(lo: float, hi: float) -> torch.Tensor:
        u = torch.rand(b, generator=generator, device="cpu").to(dev)
        return (lo + (hi - lo) * u).view(view)

    bright = uniform(max(0.0, 1 - strength), 1 + strength)
    contrast = uniform(max(0.0, 1 - strength), 1 + strength)
    sat = uniform(max(0.0, 1 - strength), 1 + strength)
    hue_max = min(strength, 0.5)
    hue = uniform(-hue_max, hue_max)
    keep = (torch.rand(b, generator=generator) < skip_prob).to(dev).view(view)
    contrast_first = bool(torch.rand(1, generator=generator) < 0.5)

    # Brightness, saturation and hue are linear in RGB: fuse them into one 3x3 matrix
    # per sample (one pass over the pixels); contrast needs the image mean.
    eye = torch.eye(3)
    luma = torch.tensor([0.299, 0.587, 0.114])
    sat_v = sat.reshape(b, 1, 1).cpu()
    sat_m = sat_v * eye + (1 - sat_v) * luma.expand(3, 3)
    mat = bright.reshape(b, 1, 1).cpu() * _hue_matrix(hue.reshape(b).cpu()) @ sat_m

    def linear(x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(b, -1, 3, x.shape[-2] * x.shape[-1])
        m = mat.to(x.device, x.dtype)
        return torch.einsum("bij,bnjp->bnip", m, flat).reshape(x.shape)

    def contrast_op(x: torch.Tensor) -> torch.Tensor:
        mean = _grayscale(x).mean(dim=(-3, -2, -1), keepdim=True)
        return (x - mean) * contrast + mean

    out = images
    if contrast_first:
        out = linear(contrast_op(out).clamp(0, 1))
    else:
        out = contrast_op(linear(out).clamp(0, 1))
    out = out.clamp(0, 1)
    return torch.where(keep, images, out)


def random_translate(
    images: torch.Tensor, translation: int = 8, *, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Random shift by up to ``translation // 2`` pixels each way, one draw per sample.

    As LIBERO's ``TranslationAug``: pad every side by ``translation // 2`` with edge
    replication, then crop a random ``H x W`` window.

    Args:
        images: ``[B, ..., C, H, W]`` float; the leading dims after ``B`` share the shift.
        translation: total shift range in pixels (0 disables).
        generator: optional torch generator.

    Returns:
        A tensor of the same shape.
    """
    pad = translation // 2
    if pad <= 0:
        return images
    shape = images.shape
    b, h, w = shape[0], shape[-2], shape[-1]
    flat = images.reshape(b, -1, h, w)
    padded = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
    oy = torch.randint(0, 2 * pad + 1, (b,), generator=generator).tolist()
    ox = torch.randint(0, 2 * pad + 1, (b,), generator=generator).tolist()
    out = torch.stack([padded[i, :, oy[i] : oy[i] + h, ox[i] : ox[i] + w] for i in range(b)])
    return out.reshape(shape)
