"""Image augmentations of LIBERO's BC policies, in plain torch (no torchvision).

Both act on a *group* of image streams of one sample at once, as LIBERO's
``DataAugGroup`` does: every camera and every step of a window gets the same colour
jitter and the same shift, so the window stays temporally consistent.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["color_jitter", "random_translate", "rgb_to_hsv", "hsv_to_rgb"]


def rgb_to_hsv(img: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] (channel dim -3) to HSV with hue in [0, 1)."""
    r, g, b = img.unbind(-3)
    maxc, _ = img.max(-3)
    minc, _ = img.min(-3)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-8), torch.zeros_like(maxc))
    safe = delta.clamp_min(1e-8)
    rc, gc, bc = (maxc - r) / safe, (maxc - g) / safe, (maxc - b) / safe
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack((h, s, maxc), dim=-3)


def hsv_to_rgb(img: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rgb_to_hsv`."""
    h, s, v = img.unbind(-3)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.to(torch.int64) % 6
    p = v * (1 - s)
    q = v * (1 - s * f)
    t = v * (1 - s * (1 - f))
    choices = (
        torch.stack((v, q, p, p, t, v), -3),
        torch.stack((t, v, v, q, p, p), -3),
        torch.stack((p, p, t, v, v, q), -3),
    )
    idx = i.unsqueeze(-3)
    return torch.stack([c.gather(-3, idx).squeeze(-3) for c in choices], dim=-3)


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
    ``[-x, x]``, capped at 0.5), applied in a random order, and each sample left as
    is with probability ``skip_prob``.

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
    order = torch.randperm(4, generator=generator).tolist()

    out = images
    for op in order:
        if op == 0:
            out = (out * bright).clamp(0, 1)
        elif op == 1:
            dims = tuple(range(-3, 0))
            mean = _grayscale(out).mean(dim=dims, keepdim=True)
            out = ((out - mean) * contrast + mean).clamp(0, 1)
        elif op == 2:
            gray = _grayscale(out)
            out = ((out - gray) * sat + gray).clamp(0, 1)
        else:
            hsv = rgb_to_hsv(out)
            h, s, v = hsv.unbind(-3)
            h = (h + hue.squeeze(-3)) % 1.0
            out = hsv_to_rgb(torch.stack((h, s, v), dim=-3)).clamp(0, 1)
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
