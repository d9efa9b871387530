"""DDP training: a 2-rank gloo job on localhost (spawned, and under ``torchrun``).

The spawned job trains the tiny policy on a Knonik dataset three times in each rank
(straight for 2 epochs; 1 epoch; resumed to 2) and records every batch's episodes,
the rollouts it evaluated and its gradients; the parent checks what the issue asks:
disjoint episodes, equal gradients and weights, one metrics file with both ranks, and a
resume that continues each rank's batch sequence. ``test_torchrun_train_command`` runs
the command line of the issue's bar.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from knonik_torchrl.errors import KnonikError
from knonik_torchrl.format import DatasetWriter
from knonik_torchrl.trainers import TrainConfig, TrainData, train
from knonik_torchrl.trainers.distributed import (
    DISTRIBUTED_METRIC_FIELDS,
    DistributedContext,
    own_rank_state,
)

TINY = {
    "image_size": 16, "resnet_widths": (8, 16), "embed_size": 16, "language_dim": 8,
    "language_hidden": 8, "transformer_layers": 1, "transformer_heads": 2,
    "transformer_head_size": 8, "transformer_mlp": 16, "gmm_hidden": 16,
}
TASK0_EPISODES = 4  # and one episode of task 1, which no rank may sample
ROLLOUTS = 5
#: Longest the 2-rank job may run (it takes ~15 s on 2 cores).
JOB_TIMEOUT_S = 300


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, episode_factory):
    path = tmp_path_factory.mktemp("ddp") / "ds"
    with DatasetWriter(path) as w:
        for i in range(TASK0_EPISODES):
            w.add_episode(episode_factory(12, size=16, seed=i), metadata={"task_id": 0,
                                                                         "demo_id": i})
        w.add_episode(episode_factory(12, size=16, seed=9), metadata={"task_id": 1})
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- the spawned job (runs in each rank's process) -------------------------------------
def _episode_of_action(data: str) -> dict[bytes, int]:
    """Every action row of the dataset (as the loader hands it out: float32) -> episode."""
    from knonik_torchrl.format import Dataset

    ds = Dataset(data)
    return {row.tobytes(): i for i in range(len(ds))
            for row in ds.read_episode(i, keys=["actions"])["actions"].astype("float32")}


class _Recorder:
    """Forwards a loader and records the episodes of every batch it hands out (found
    from the windows' first actions: the common batch format has no episode key)."""

    def __init__(self, loader, log, episode_of):
        self.loader, self.log, self.episode_of = loader, log, episode_of

    def __iter__(self):
        for batch in self.loader:
            first = batch["actions"][:, 0].numpy()
            self.log.append(sorted({self.episode_of[row.tobytes()] for row in first}))
            yield batch

    def state_dict(self):
        return self.loader.state_dict()

    def load_state_dict(self, state):
        self.loader.load_state_dict(state)

    def close(self):
        self.loader.close()


def _rank_job(rank: int, port: int, data: str, root: str) -> None:
    import importlib

    import torch.distributed as dist

    # (the package's ``evaluate`` attribute is the function, not the module)
    evaluate_module = importlib.import_module("knonik_torchrl.trainers.evaluate")
    offline = importlib.import_module("knonik_torchrl.trainers.offline")
    from knonik_torchrl.loaders import make_dataloader
    from knonik_torchrl.samplers.window_sampler import KnonikWindowSampler
    from knonik_torchrl.trainers import Trainer
    from knonik_torchrl.trainers.evaluate import RolloutResult

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=2)
    report: dict = {"rank": rank}
    # The sampler takes rank and world size from the group; explicit arguments win.
    default, explicit = KnonikWindowSampler(4), KnonikWindowSampler(4, rank=0, world_size=1)
    loader = make_dataloader(data, batch_size=2, seq_len=4, cache_dir=f"{root}/cache")
    report["sampler"] = [default.rank, default.world_size, explicit.rank, explicit.world_size,
                         loader.batch_sampler.sampler.rank, loader.batch_sampler.sampler.world_size]

    # No simulator in the suite: each rollout's outcome is a function of its index.
    ran: list[int] = []

    def fake_rollouts(policy, task_id, policy_task, indices, **kwargs):
        ran.extend(indices)
        return [RolloutResult(k, k % 50, k % 2 == 0, 10, 0.0) for k in indices]

    evaluate_module._run_rollouts = fake_rollouts
    offline._task_instruction = lambda task, suite: None  # skip importing LIBERO
    logs: dict[str, list] = {}
    real_open, episode_of = offline.open_training_data, _episode_of_action(data)

    def recording_open(*args, **kwargs):
        opened = real_open(*args, **kwargs)
        opened.loader = _Recorder(opened.loader, logs.setdefault(current, []), episode_of)
        return opened

    offline.open_training_data = recording_open
    base = {"data": data, "task": 0, "policy_overrides": TINY, "batch_size": 4, "seq_len": 5,
            "steps_per_epoch": 2, "progress": False, "lr": 1e-3, "num_threads": 1,
            "num_workers": 0, "loader_kwargs": {"cache_dir": f"{root}/cache"},
            "eval_every": 1, "eval_rollouts": ROLLOUTS}
    for current, kw in (("straight", {"out": f"{root}/straight", "epochs": 2}),
                        ("first", {"out": f"{root}/split", "epochs": 1}),
                        ("resumed", {"out": f"{root}/split", "epochs": 2,
                                     "resume": f"{root}/split/latest.pt"})):
        trainer = Trainer(TrainConfig(**base, **kw))
        trainer.run()
        if current == "straight":
            grads = [p.grad.clone() for p in trainer.policy.parameters()]
            params = [p.detach().clone() for p in trainer.policy.parameters()]
            torch.save({"grads": grads, "params": params}, f"{root}/tensors_{rank}.pt")
            report["rollouts_run"] = list(ran)
    report["batches"] = logs
    with open(f"{root}/rank_{rank}.json", "w") as f:
        json.dump(report, f)
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def job(dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp_job")
    context = torch.multiprocessing.spawn(
        _rank_job, args=(_free_port(), str(dataset), str(root)), nprocs=2, join=False)
    deadline = time.monotonic() + JOB_TIMEOUT_S  # a rank left waiting must not hang the suite
    while not context.join(timeout=5):  # raises when a rank failed
        if time.monotonic() > deadline:
            alive = [r for r, p in enumerate(context.processes) if p.is_alive()]
            for process in context.processes:
                process.kill()
            pytest.fail(f"the 2-rank job did not end within {JOB_TIMEOUT_S} s: ranks {alive} "
                        "still running (waiting in a collective the other rank left)")
    reports = [json.loads((root / f"rank_{r}.json").read_text()) for r in range(2)]
    return root, reports


@pytest.mark.slow
def test_samplers_take_rank_and_world_size_from_the_group(job):
    _, reports = job
    assert [r["sampler"] for r in reports] == [[0, 2, 0, 1, 0, 2], [1, 2, 0, 1, 1, 2]]


@pytest.mark.slow
def test_ranks_sample_disjoint_episodes_of_the_task(job, dataset):
    _, reports = job
    seen = [{e for batch in r["batches"]["straight"] for e in batch} for r in reports]
    assert seen[0] and seen[1] and not seen[0] & seen[1]
    assert seen[0] | seen[1] <= set(range(TASK0_EPISODES))  # task 1's episode: never


@pytest.mark.slow
def test_gradients_and_weights_agree_across_ranks(job):
    root, _ = job
    t = [torch.load(root / f"tensors_{r}.pt", weights_only=True) for r in range(2)]
    assert len(t[0]["grads"]) == len(t[1]["grads"]) > 0
    for g0, g1 in zip(t[0]["grads"], t[1]["grads"], strict=True):
        torch.testing.assert_close(g0, g1, rtol=0, atol=0)
    for p0, p1 in zip(t[0]["params"], t[1]["params"], strict=True):
        torch.testing.assert_close(p0, p1, rtol=0, atol=0)
    assert any(g.abs().sum() > 0 for g in t[0]["grads"])


@pytest.mark.slow
def test_rank_zero_writes_one_metrics_file_with_every_rank(job):
    root, reports = job
    metrics = json.loads((root / "straight" / "metrics.json").read_text())
    assert metrics["world_size"] == 2 and metrics["backend"] == "gloo"
    assert [r["rank"] for r in metrics["ranks"]] == [0, 1]
    for entry in metrics["ranks"]:
        assert entry["steps"] == 4
        assert entry["batch_fetch_s"]["count"] == 4 and entry["step_time_s"]["count"] == 4
        assert 0 <= entry["data_wait_fraction"] < 1
    # history.jsonl is appended to: a second writer would have doubled its lines
    assert len((root / "straight" / "history.jsonl").read_text().splitlines()) == 2
    # evaluation: rank r ran rollouts r, r + 2, ...; the record holds all of them
    assert [r["rollouts_run"] for r in reports] == [[0, 2, 4, 0, 2, 4], [1, 3, 1, 3]]
    assert [c["rollouts"] for c in metrics["success_curve"]] == [ROLLOUTS, ROLLOUTS]
    assert metrics["success_rate"] == 3 / 5
    ckpt = torch.load(root / "straight" / "latest.pt", weights_only=True)
    assert ckpt["distributed"]["world_size"] == 2
    samplers = [r["loader_state"]["sampler"] for r in ckpt["distributed"]["ranks"]]
    assert [(s["rank"], s["world_size"]) for s in samplers] == [(0, 2), (1, 2)]


@pytest.mark.slow
def test_resume_continues_every_ranks_sequence(job):
    root, reports = job
    for r in reports:
        straight, first, resumed = (r["batches"][k] for k in ("straight", "first", "resumed"))
        assert len(straight) == 4 and len(first) == 2 and len(resumed) == 2
        assert first == straight[:2]  # the same seed: the same batches of this rank
        assert resumed == straight[2:]  # the resumed rank continues where it stopped
    assert reports[0]["batches"]["straight"] != reports[1]["batches"]["straight"]
    a = json.loads((root / "straight" / "metrics.json").read_text())
    b = json.loads((root / "split" / "metrics.json").read_text())
    assert a["loss_curve"] == b["loss_curve"]
    wa = torch.load(root / "straight" / "latest.pt", weights_only=True)["policy"]
    wb = torch.load(root / "split" / "latest.pt", weights_only=True)["policy"]
    for key, value in wa.items():
        torch.testing.assert_close(wb[key], value, msg=key)


# --- the bar: torchrun + the knonik command ----------------------------------
def _knonik_command() -> list[str]:
    script = Path(sys.executable).with_name("knonik")
    found = str(script) if script.exists() else shutil.which("knonik")
    return [found] if found else ["-m", "knonik_torchrl.cli"]


@pytest.mark.slow
def test_torchrun_train_command(dataset, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
           "2", *_knonik_command(), "train", "--data", str(dataset), "--task", "0",
           "--config", "cpu-small", "--loader", "knonik", "--epochs", "1",
           "--steps-per-epoch", "3", "--batch-size", "4", "--eval-every", "0", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "KNONIK_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["world_size"] == 2 and len(metrics["ranks"]) == 2
    assert [r["steps"] for r in metrics["ranks"]] == [3, 3] and metrics["steps"] == 3
    assert proc.stdout.count("metrics: ") == 1  # rank 0 alone reports
    assert "ranks: 2 (gloo)" in proc.stdout
    ckpt = torch.load(out / "latest.pt", weights_only=True)
    assert len(ckpt["distributed"]["ranks"]) == 2


# --- single process: nothing changes ---------------------------------------------------
def _batches(n: int = 2, b: int = 4, t: int = 5) -> list[TensorDict]:
    g = torch.Generator().manual_seed(0)

    def image():
        return torch.randint(0, 256, (b, t, 16, 16, 3), dtype=torch.uint8, generator=g)

    return [TensorDict({
        "obs": {"agentview_rgb": image(), "eye_in_hand_rgb": image(),
                "joint_states": torch.randn(b, t, 7, generator=g),
                "gripper_states": torch.randn(b, t, 2, generator=g)},
        "actions": torch.rand(b, t, 7, generator=g) * 1.6 - 0.8,
        "mask": torch.ones(b, t, dtype=torch.bool),
    }, batch_size=[b, t]) for _ in range(n)]


def test_single_process_run_has_no_distributed_fields(tmp_path, monkeypatch):
    import knonik_torchrl.trainers.offline as offline

    monkeypatch.setattr(offline, "_task_instruction", lambda task, suite: None)
    cfg = TrainConfig(out=str(tmp_path / "run"), policy_overrides=TINY, batch_size=4,
                      seq_len=5, epochs=1, steps_per_epoch=2, progress=False, num_threads=1)
    metrics = train(cfg, data=TrainData(loader=_batches()))
    assert not set(DISTRIBUTED_METRIC_FIELDS) & set(metrics)
    ckpt = torch.load(tmp_path / "run" / "latest.pt", weights_only=True)
    assert "distributed" not in ckpt


def test_resume_across_world_sizes_is_refused():
    two = DistributedContext(1, 2, 1, "gloo", torch.device("cpu"))
    with pytest.raises(KnonikError, match=re.escape(
            "'latest.pt' was written by a job of world_size 1, but this run has world_size 2; "
            "resume it with a single process (no torchrun), or start a new run")):
        own_rank_state({"trainer": {}}, two, "'latest.pt'")
    with pytest.raises(KnonikError, match=re.escape(
            "'latest.pt' was written by a job of world_size 2, but this run has world_size 1; "
            "resume it with torchrun and 2 processes in all (--nnodes x --nproc-per-node)")):
        own_rank_state({"distributed": {"world_size": 2, "ranks": []}}, None, "'latest.pt'")
    with pytest.raises(KnonikError, match=re.escape(
            "the 'distributed' entry's 'ranks' must list 2 dicts with keys ['rank', "
            "'loader_state', 'rng', 'timer']")):
        own_rank_state({"distributed": {"world_size": 2, "ranks": [{}, {}]}}, two, "'x.pt'")
    entry = {"rank": 1, "loader_state": {"pos": 3}, "rng": {}, "timer": {}}
    ckpt = {"distributed": {"world_size": 2, "ranks": [{**entry, "rank": 0}, entry]}}
    assert own_rank_state(ckpt, two, "'x.pt'") == entry
