"""Rollout evaluation: result bookkeeping, video writing, and one real LIBERO rollout."""

from __future__ import annotations

import json

import numpy as np
import pytest

from knonik_torchrl.trainers import EvalResult, RolloutResult
from knonik_torchrl.trainers.evaluate import write_video
from knonik_torchrl.trainers.summary import format_eval_summary


def test_eval_result_success_and_wilson_interval():
    res = EvalResult(task_id=3, rollouts=[
        RolloutResult(k, k % 50, success=k % 2 == 0, length=100 + k, time_s=1.0)
        for k in range(20)
    ])
    assert res.successes == 10 and res.success_rate == 0.5
    d = res.to_dict()
    assert d["wilson95"] == pytest.approx([0.2993, 0.7007], abs=1e-4)
    assert d["mean_length"] == pytest.approx(109.5)
    assert [r["init_state"] for r in d["per_rollout"]][:3] == [0, 1, 2]
    assert "10/20 successes = 50.0%" in format_eval_summary(res)
    json.dumps(d)


def test_write_video(tmp_path):
    av = pytest.importorskip("av")
    frames = [np.full((32, 32, 3), i * 20, dtype=np.uint8) for i in range(6)]
    path = write_video(frames, tmp_path / "v.mp4")
    with av.open(str(path)) as c:
        assert sum(1 for _ in c.decode(video=0)) == 6


@pytest.mark.libero
def test_one_short_rollout_in_libero(tmp_path):
    import torch

    from knonik_torchrl.policies import BCTransformerPolicy, get_policy_config
    from knonik_torchrl.trainers import evaluate, save_checkpoint

    torch.manual_seed(0)
    cfg = get_policy_config("cpu-small").replace(
        resnet_widths=(8, 16), transformer_layers=1, gmm_hidden=32
    )
    ckpt = save_checkpoint(tmp_path / "p.pt", BCTransformerPolicy(cfg),
                           train_config={"task": 0})
    result = evaluate(ckpt, 0, rollouts=1, max_steps=3, progress=False,
                      video_dir=tmp_path / "videos", videos=1, out=tmp_path / "eval.json")
    assert result.n == 1 and result.rollouts[0].length <= 3
    assert result.rollouts[0].init_state == 0 and not result.rollouts[0].success
    assert (tmp_path / "eval.json").is_file()
    assert list((tmp_path / "videos").glob("*.mp4"))
