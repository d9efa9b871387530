"""BC-Transformer: shapes for both configs, GMM head, augmentations, acting queue."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict

from knonik_torchrl.policies import (
    BCTransformerPolicy,
    GMMHead,
    PolicyConfig,
    color_jitter,
    get_policy_config,
    preprocess_images,
    random_translate,
)
from knonik_torchrl.policies.transformer import temporal_mask


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one torch thread is faster, and much faster on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


TINY = get_policy_config("cpu-small").replace(
    image_size=16, resnet_widths=(8, 16), embed_size=16, language_dim=8, language_hidden=8,
    transformer_layers=1, transformer_heads=2, transformer_head_size=8, transformer_mlp=16,
    gmm_hidden=16,
)


def make_batch(b: int, t: int, size: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "obs": {
                "agentview_rgb": torch.randint(0, 256, (b, t, size, size, 3), dtype=torch.uint8,
                                               generator=g),
                "eye_in_hand_rgb": torch.randint(0, 256, (b, t, size, size, 3),
                                                 dtype=torch.uint8, generator=g),
                "joint_states": torch.randn(b, t, 7, generator=g, dtype=torch.float64),
                "gripper_states": torch.randn(b, t, 2, generator=g),
            },
            "actions": torch.rand(b, t, 7, generator=g) * 2 - 1,
            "mask": torch.ones(b, t, dtype=torch.bool),
        },
        batch_size=[b, t],
    )


@pytest.mark.parametrize("name", ["paper", "cpu-small"], ids=["paper", "cpu-small"])
def test_forward_backward_shapes(name):
    torch.manual_seed(0)
    policy = BCTransformerPolicy(name)
    batch = make_batch(2, 3, 128)
    dist = policy(batch["obs"], torch.zeros(2, dtype=torch.long), augment=True)
    assert dist.batch_shape == (2, 3) and dist.event_shape == (7,)
    loss = policy.loss(batch, 0)
    loss.backward()
    assert math.isfinite(loss.item())
    grads = [p.grad for p in policy.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)


def test_paper_config_matches_libero():
    cfg = get_policy_config("paper")
    assert (cfg.transformer_layers, cfg.transformer_heads, cfg.transformer_head_size) == (4, 6, 64)
    assert (cfg.transformer_mlp, cfg.transformer_dropout, cfg.seq_len) == (256, 0.1, 10)
    assert (cfg.gmm_modes, cfg.gmm_hidden, cfg.gmm_layers) == (5, 1024, 2)
    assert (cfg.color_jitter, cfg.translation, cfg.resnet_widths) == (0.3, 8, (64, 128))
    policy = BCTransformerPolicy(cfg)
    tokens = policy.spatial_encode(make_batch(1, 2, 128)["obs"], torch.zeros(1, dtype=torch.long))
    # language + joint + gripper + two cameras, embed 64
    assert tokens.shape == (1, 2, 5, 64)


def test_unknown_config_is_named():
    with pytest.raises(ValueError, match=re.escape("unknown policy config 'huge'")):
        get_policy_config("huge")


def test_config_round_trips_through_dict():
    cfg = TINY.replace(language="learned")
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg


def test_causal_mask_blocks_the_future():
    policy = BCTransformerPolicy(TINY).eval()
    batch = make_batch(1, 4, 16)
    tid = torch.zeros(1, dtype=torch.long)
    ref = policy(batch["obs"], tid).component_distribution.base_dist.loc[:, :2]
    changed = batch.clone()
    changed["obs", "joint_states"][:, 2:] += 10.0
    out = policy(changed["obs"], tid).component_distribution.base_dist.loc[:, :2]
    torch.testing.assert_close(ref, out)
    assert temporal_mask(2, 2).tolist() == [
        [True, True, False, False], [True, True, False, False],
        [True, True, True, True], [True, True, True, True],
    ]


def test_gmm_log_prob_and_sample():
    torch.manual_seed(0)
    head = GMMHead(4, 3, hidden=8, layers=2, modes=5)
    dist = head(torch.randn(6, 4))
    assert dist.sample().shape == (6, 3)
    x = torch.zeros(6, 3)
    comp = dist.component_distribution
    manual = torch.logsumexp(
        comp.log_prob(x.unsqueeze(1)) + torch.log_softmax(dist.mixture_distribution.logits, -1),
        dim=-1,
    )
    torch.testing.assert_close(dist.log_prob(x), manual)
    assert dist.sample().abs().max() < 10  # tanh means, small stds at init
    mask = torch.tensor([True, True, False, False, False, False])
    torch.testing.assert_close(GMMHead.nll(dist, x, mask), -dist.log_prob(x)[:2].mean())


def test_gmm_fits_a_bimodal_target():
    torch.manual_seed(0)
    head = GMMHead(1, 1, hidden=32, layers=2, modes=2)
    opt = torch.optim.Adam(head.parameters(), 3e-3)
    target = torch.where(torch.rand(512, 1) < 0.5, -0.5, 0.5) + 0.05 * torch.randn(512, 1)
    for _ in range(150):
        loss = GMMHead.nll(head(torch.ones(512, 1)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    dist = head(torch.ones(1, 1))
    means = sorted(dist.component_distribution.base_dist.loc.flatten().tolist())
    assert abs(means[0] + 0.5) < 0.1 and abs(means[1] - 0.5) < 0.1
    probs = dist.mixture_distribution.probs.flatten()
    assert probs.min() > 0.3


def test_preprocess_images():
    img = torch.full((2, 3, 8, 8, 3), 255, dtype=torch.uint8)
    out = preprocess_images(img, 4)
    assert out.shape == (2, 3, 3, 4, 4) and out.dtype == torch.float32
    torch.testing.assert_close(out, torch.ones_like(out))
    assert preprocess_images(img, None).shape == (2, 3, 3, 8, 8)


def test_color_jitter_shares_one_draw_per_sample():
    g = torch.Generator().manual_seed(1)
    base = torch.rand(4, 1, 1, 3, 8, 8, generator=g)
    images = base.expand(4, 2, 3, 3, 8, 8).contiguous()  # 2 cameras x 3 steps, same frame
    out = color_jitter(images, 0.3, skip_prob=0.0, generator=torch.Generator().manual_seed(2))
    assert out.shape == images.shape
    assert out.min() >= 0 and out.max() <= 1
    torch.testing.assert_close(out[:, :1, :1].expand_as(out), out)  # same for cams and steps
    assert not torch.allclose(out, images)
    assert not torch.allclose(out[0], out[1])  # different samples, different draws
    torch.testing.assert_close(color_jitter(images, 0.0), images)
    kept = color_jitter(images, 0.3, skip_prob=1.0)
    torch.testing.assert_close(kept, images)


def test_random_translate_shifts_within_range():
    img = torch.zeros(16, 2, 3, 12, 12)
    img[..., 6, 6] = 1.0
    out = random_translate(img, 8, generator=torch.Generator().manual_seed(0))
    assert out.shape == img.shape
    for i in range(16):
        ys, xs = torch.nonzero(out[i, 0, 0], as_tuple=True)
        assert len(ys) == 1 and abs(int(ys[0]) - 6) <= 4 and abs(int(xs[0]) - 6) <= 4
        torch.testing.assert_close(out[i, 0], out[i, 1])  # same shift for both streams
    torch.testing.assert_close(random_translate(img, 0), img)


def test_act_keeps_a_window_of_history():
    torch.manual_seed(0)
    policy = BCTransformerPolicy(TINY.replace(seq_len=3)).eval()
    step = make_batch(1, 1, 16)["obs"][:, 0]
    policy.reset()
    for i in range(5):
        action = policy.act(step, 0)
        assert action.shape == (1, 7)
        assert len(policy._queue) == min(i + 1, 3)
    policy.reset()
    assert policy._queue == []


def test_learned_language_is_the_default_and_minilm_is_optional():
    policy = BCTransformerPolicy(TINY)
    assert policy.task_embedding.kind == "learned"
    with pytest.raises(ValueError, match=re.escape("unknown language kind 'bert'")):
        BCTransformerPolicy(TINY.replace(language="bert"))


def test_action_noise_perturbs_training_targets_only():
    torch.manual_seed(0)
    clean = BCTransformerPolicy(TINY.replace(color_jitter=0.0, translation=0))
    noisy = BCTransformerPolicy(TINY.replace(color_jitter=0.0, translation=0, action_noise=0.1))
    noisy.load_state_dict(clean.state_dict())
    batch = make_batch(2, 3, 16)
    for p in (clean, noisy):
        p.eval()
    assert torch.equal(clean.loss(batch, 0), noisy.loss(batch, 0))  # evaluation: clean targets
    noisy.train()
    clean.train()
    torch.manual_seed(1)
    a = noisy.loss(batch, 0)
    torch.manual_seed(1)
    b = clean.loss(batch, 0)  # same dropout draws; only the target noise differs
    assert not torch.allclose(a, b)
