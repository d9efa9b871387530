"""Offline trainer: tiny epochs on synthetic batches, metrics.json fields, resume, loaders."""

from __future__ import annotations

import importlib.util
import json
import math
import re
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from knonik_torchrl.errors import EpisodeNotFoundError, KnonikError
from knonik_torchrl.format import DatasetWriter
from knonik_torchrl.metrics.stats import distribution
from knonik_torchrl.trainers import (
    METRIC_FIELDS,
    TrainConfig,
    TrainData,
    load_checkpoint,
    load_policy,
    train,
)

HAS_ROBOMIMIC = importlib.util.find_spec("robomimic") is not None

TINY = {
    "image_size": 16, "resnet_widths": (8, 16), "embed_size": 16, "language_dim": 8,
    "language_hidden": 8, "transformer_layers": 1, "transformer_heads": 2,
    "transformer_head_size": 8, "transformer_mlp": 16, "gmm_hidden": 16,
}


def synthetic_batches(n: int = 3, b: int = 4, t: int = 5, size: int = 16) -> list[TensorDict]:
    g = torch.Generator().manual_seed(0)
    out = []
    for _ in range(n):
        out.append(TensorDict({
            "obs": {
                "agentview_rgb": torch.randint(0, 256, (b, t, size, size, 3), dtype=torch.uint8,
                                               generator=g),
                "eye_in_hand_rgb": torch.randint(0, 256, (b, t, size, size, 3),
                                                 dtype=torch.uint8, generator=g),
                "joint_states": torch.randn(b, t, 7, generator=g),
                "gripper_states": torch.randn(b, t, 2, generator=g),
            },
            "actions": torch.rand(b, t, 7, generator=g) * 1.6 - 0.8,
            "mask": torch.ones(b, t, dtype=torch.bool),
        }, batch_size=[b, t]))
    return out


def config(tmp_path, **kw) -> TrainConfig:
    base = {"out": str(tmp_path / "run"), "policy_overrides": TINY, "batch_size": 4,
            "seq_len": 5, "epochs": 2, "progress": False, "lr": 1e-3, "num_threads": 1}
    base.update(kw)
    return TrainConfig(**base)


class ColdFirstPass:
    """Yields ``batches`` on every pass, each ``delay`` seconds late on the first pass only
    (as a loader that opens and decodes its episodes once)."""

    def __init__(self, batches: list[TensorDict], delay: float) -> None:
        self.batches, self.delay, self.passes = batches, delay, 0

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        cold, self.passes = self.passes == 0, self.passes + 1
        for batch in self.batches:
            if cold:
                time.sleep(self.delay)
            yield batch


def test_two_epochs_write_every_metric(tmp_path):
    loader = ColdFirstPass(synthetic_batches(), delay=0.05)
    metrics = train(config(tmp_path), data=TrainData(loader=loader))
    run = tmp_path / "run"
    on_disk = json.loads((run / "metrics.json").read_text())
    assert set(METRIC_FIELDS) <= set(on_disk)
    assert on_disk["complete"] is True and metrics["epochs"] == 2 and metrics["steps"] == 6
    for name in ("batch_fetch_s", "batch_fetch_cold_s", "batch_fetch_warm_s",
                 "inter_step_gap_s", "step_time_s"):
        assert set(on_disk[name]) >= {"mean", "p50", "p90", "p99", "max", "count"}
    # batch fetch split at the end of epoch 1: the cold pass (3 steps), then the warm one
    fetch = np.load(run / "timings.npz")["fetch_s"]
    cold, warm = on_disk["batch_fetch_cold_s"], on_disk["batch_fetch_warm_s"]
    assert cold == distribution(fetch[:3]) and warm == distribution(fetch[3:])
    assert (cold["count"], warm["count"]) == (3, 3) and loader.passes == 2
    assert all(math.isfinite(d[k]) for d in (cold, warm) for k in ("mean", "p99", "max"))
    assert cold["min"] >= 0.05  # every first-pass batch slept
    assert warm["mean"] <= on_disk["batch_fetch_s"]["mean"] <= cold["mean"]
    # the gap across the epoch end counts from the end of the checkpoint (its fetch is
    # data wait): every step but the first has one
    assert on_disk["inter_step_gap_s"]["count"] == 5
    assert 0.0 < on_disk["compute_utilisation"] <= 1.0
    assert on_disk["compute_device"] == "cpu" and "CPU" in on_disk["utilisation_label"]
    assert on_disk["peak_rss_bytes"] > 0 and on_disk["time_to_first_batch_s"] >= 0
    assert on_disk["throughput_samples_per_s"] > 0 and on_disk["estimated_cost"] > 0
    assert on_disk["success_rate"] is None  # no evaluation asked for
    assert [p["epoch"] for p in on_disk["loss_curve"]] == [1, 2]
    timings = np.load(run / "timings.npz")
    assert timings["step_s"].shape == (6,) and timings["loss"].shape == (6,)
    assert (run / "hardware.jsonl").read_text().strip()
    assert len((run / "history.jsonl").read_text().splitlines()) == 2
    assert (run / "best.pt").is_file() and (run / "latest.pt").is_file()


def test_loss_falls(tmp_path):
    batches = synthetic_batches(n=1)
    metrics = train(config(tmp_path, epochs=4, steps_per_epoch=5, lr=3e-3),
                    data=TrainData(loader=batches))
    losses = [p["loss"] for p in metrics["loss_curve"]]
    assert losses[-1] < losses[0] - 0.3


class RngHungryLoader:
    """Yields the same batches but draws from torch's global RNG, as a DataLoader does."""

    def __init__(self, batches: list[TensorDict]) -> None:
        self.batches = batches

    def __iter__(self):
        for batch in self.batches:
            torch.rand(100)
            yield batch


def test_loader_rng_use_does_not_change_training(tmp_path):
    torch.rand(7)  # whatever ran before in this process must not matter either
    plain = train(config(tmp_path / "a", steps_per_epoch=3),
                  data=TrainData(loader=synthetic_batches()))
    hungry = train(config(tmp_path / "b", steps_per_epoch=3),
                   data=TrainData(loader=RngHungryLoader(synthetic_batches())))
    timings = [np.load(tmp_path / x / "run" / "timings.npz")["loss"] for x in ("a", "b")]
    np.testing.assert_array_equal(timings[0], timings[1])
    assert plain["loss_curve"] == hungry["loss_curve"]


def test_resume_continues_from_the_checkpoint(tmp_path):
    batches = synthetic_batches()
    history = tmp_path / "run" / "history.jsonl"
    # a slow first process (0.3 s a batch), so its wall time outweighs the resumed one's
    train(config(tmp_path, epochs=1), data=TrainData(loader=ColdFirstPass(batches, 0.3)))
    ckpt = load_checkpoint(tmp_path / "run" / "latest.pt")
    assert ckpt["trainer"]["epoch"] == 0
    # a crash between epoch 2's history line and its checkpoint left that line behind
    with open(history, "a") as f:
        f.write(json.dumps({"epoch": 2, "loss": 0.0}) + "\n")
    resumed = train(config(tmp_path, epochs=3, resume=str(tmp_path / "run" / "latest.pt")),
                    data=TrainData(loader=batches))
    assert [p["epoch"] for p in resumed["loss_curve"]] == [1, 2, 3]
    lines = [json.loads(line) for line in history.read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2, 3]  # one line per epoch of the run
    assert [r["loss"] for r in lines] == [p["loss"] for p in resumed["loss_curve"]]
    # wall time (and cost) go on from the checkpoint's: they covered the last process only
    walls = [r["wall_time_s"] for r in lines]
    assert walls == sorted(walls) and resumed["total_wall_time_s"] >= walls[-1]
    assert resumed["total_wall_time_s"] >= resumed["train_time_s"]
    assert resumed["steps"] == 9
    # the fetch split stays at the end of the run's first epoch, across the resume
    assert resumed["batch_fetch_cold_s"]["count"] == 3
    assert resumed["batch_fetch_warm_s"]["count"] == 6
    policy, ckpt = load_policy(tmp_path / "run" / "latest.pt")
    assert ckpt["trainer"]["epoch"] == 2 and not policy.training
    # the same three epochs without interruption give the same weights
    straight = tmp_path / "straight"
    train(config(tmp_path, epochs=3, out=str(straight)), data=TrainData(loader=batches))
    want = load_policy(straight / "latest.pt")[0].state_dict()
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(value, want[key], msg=key)


def test_missing_checkpoint_is_named(tmp_path):
    with pytest.raises(EpisodeNotFoundError, match=re.escape("checkpoint")):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"x": 1}, bad)
    with pytest.raises(KnonikError, match=re.escape("is not a knonik BC checkpoint")):
        load_checkpoint(bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip or a pickle")
    with pytest.raises(KnonikError, match=re.escape(f"{str(junk)!r} is not a readable checkpoint")):
        load_checkpoint(junk)


class _Payload:
    """Unpickling this calls ``open(marker, "w")``: any code that ran leaves the file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("where", ["top", "trainer"], ids=["top-level", "nested"])
def test_a_pickled_payload_in_a_checkpoint_never_runs(tmp_path, where):
    from knonik_torchrl.cli import main
    from knonik_torchrl.trainers.checkpoint import FORMAT

    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pt"
    payload = {"format": FORMAT, "policy_config": {}, "policy": {}}
    if where == "top":
        payload["x"] = _Payload(marker)
    else:
        payload["trainer"] = {"epoch": 0, "rng": _Payload(marker)}
    torch.save(payload, evil)
    with pytest.raises(KnonikError, match=re.escape("unpickling them could run code")):
        load_checkpoint(evil)
    with pytest.raises(KnonikError, match=re.escape(str(evil))):
        load_policy(evil)
    assert main(["eval", "--checkpoint", str(evil), "--task", "0", "--rollouts", "1"]) == 2
    assert not marker.exists()


def test_checkpoints_load_with_weights_only(tmp_path):
    train(config(tmp_path, epochs=1), data=TrainData(loader=synthetic_batches()))
    ck = torch.load(tmp_path / "run" / "latest.pt", weights_only=True)
    assert ck["trainer"]["epoch"] == 0


class PositionedLoader:
    """Endless batches with a sampling position (``state_dict``), as the real loaders have."""

    def __init__(self, batches: list[TensorDict]) -> None:
        self.batches, self.pos = batches, 0

    def __iter__(self):
        while True:
            batch = self.batches[self.pos % len(self.batches)]
            self.pos += 1
            yield batch

    def state_dict(self):
        return {"pos": self.pos}

    def load_state_dict(self, state):
        self.pos = int(state["pos"])


#: The ``"trainer"`` entry of format knonik-bc-checkpoint/2, as the trainer wrote it
#: before TrainState: key order and value types. Runs of a study that is still going
#: are resumed from checkpoints of this layout.
V2_TRAINER_TYPES = {
    "epoch": int, "history": list, "evals": list, "step_losses": list, "best_success": float,
    "train_time_s": float, "time_to_first_batch_s": float, "timer": dict,
    "loader_state": dict, "rng": dict,
}


def test_checkpoint_trainer_entry_keeps_the_v2_layout(tmp_path):
    train(config(tmp_path, epochs=1, steps_per_epoch=2),
          data=TrainData(loader=PositionedLoader(synthetic_batches())))
    ck = torch.load(tmp_path / "run" / "latest.pt", weights_only=True)
    assert list(ck) == ["format", "policy_config", "instructions", "policy", "train_config",
                        "optimizer", "trainer"]
    assert ck["format"] == "knonik-bc-checkpoint/2"
    st = ck["trainer"]
    assert list(st) == list(V2_TRAINER_TYPES)
    assert {k: type(v) for k, v in st.items()} == V2_TRAINER_TYPES
    assert st["epoch"] == 0 and st["best_success"] == -1.0 and st["loader_state"] == {"pos": 2}
    assert list(st["timer"]) == ["fetch_times", "step_times", "gaps", "step_ends",
                                 "time_to_first_batch"]
    assert list(st["rng"]) == ["python", "numpy", "torch"]
    assert [type(x) for x in st["step_losses"]] == [float, float]
    assert list(st["history"][0]) == ["epoch", "loss", "lr", "epoch_time_s", "train_time_s",
                                      "wall_time_s", "steps"]


def test_resume_from_a_checkpoint_written_before_train_state(tmp_path):
    """A latest.pt in the layout the trainer wrote before TrainState (the dict built
    literally here, as the old code built it) resumes exactly."""
    cfg = {"steps_per_epoch": 2, "epochs": 3}
    train(config(tmp_path, **{**cfg, "epochs": 1}),
          data=TrainData(loader=PositionedLoader(synthetic_batches())))
    first = torch.load(tmp_path / "run" / "latest.pt", weights_only=True)
    rng, losses = first["trainer"]["rng"], first["trainer"]["step_losses"]
    epoch1 = first["trainer"]["history"][0]
    legacy = tmp_path / "legacy.pt"
    torch.save({
        "format": "knonik-bc-checkpoint/2",
        "policy_config": first["policy_config"],
        "instructions": first["instructions"],
        "policy": first["policy"],
        "train_config": first["train_config"],
        "optimizer": first["optimizer"],
        "trainer": {
            "epoch": 0,
            "history": [{"epoch": 1, "loss": epoch1["loss"], "lr": epoch1["lr"],
                         "epoch_time_s": 0.5, "train_time_s": 0.5, "wall_time_s": 2.0,
                         "steps": 2}],
            "evals": [],
            "step_losses": [float(losses[0]), float(losses[1])],
            "best_success": -1.0,
            "train_time_s": 0.5,
            "time_to_first_batch_s": 0.25,
            "timer": {"fetch_times": [0.01, 0.01], "step_times": [0.2, 0.2], "gaps": [0.05],
                      "step_ends": [0.3, 0.55], "time_to_first_batch": 0.25},
            "loader_state": {"pos": 2},
            "rng": {"python": rng["python"], "numpy": rng["numpy"], "torch": rng["torch"]},
        },
    }, legacy)
    resumed = train(config(tmp_path, resume=str(legacy), **cfg),
                    data=TrainData(loader=PositionedLoader(synthetic_batches())))
    straight = train(config(tmp_path, out=str(tmp_path / "straight"), **cfg),
                     data=TrainData(loader=PositionedLoader(synthetic_batches())))
    assert resumed["loss_curve"] == straight["loss_curve"]
    assert resumed["steps"] == 6 and resumed["time_to_first_batch_s"] == 0.25
    assert resumed["train_time_s"] > 0.5
    timings = np.load(tmp_path / "run" / "timings.npz")
    np.testing.assert_array_equal(timings["fetch_s"][:2], [0.01, 0.01])
    np.testing.assert_array_equal(timings["loss"],
                                  np.load(tmp_path / "straight" / "timings.npz")["loss"])
    got, ck = load_policy(tmp_path / "run" / "latest.pt")
    assert ck["trainer"]["epoch"] == 2 and ck["trainer"]["loader_state"] == {"pos": 6}
    assert ck["trainer"]["history"][0]["epoch_time_s"] == 0.5
    want = load_policy(tmp_path / "straight" / "latest.pt")[0].state_dict()
    for key, value in got.state_dict().items():
        torch.testing.assert_close(value, want[key], msg=key)


def test_train_state_round_trip_and_older_entries():
    from knonik_torchrl.trainers import TrainState

    state = TrainState(epoch=3, history=[{"epoch": 4, "loss": 1.0}], step_losses=[1.0, 2.0],
                       best_success=0.5, train_time_s=12.0, time_to_first_batch_s=0.1,
                       timer={"fetch_times": [0.1]}, loader_state={"pos": 7},
                       rng={"python": (3, (1, 2), None)})
    assert TrainState.from_dict(state.to_dict()) == state and state.next_epoch == 4
    older = {k: v for k, v in state.to_dict().items()
             if k not in ("time_to_first_batch_s", "loader_state")}
    back = TrainState.from_dict(older)
    assert back.time_to_first_batch_s is None and back.loader_state is None
    assert back.epoch == 3 and back.step_losses == [1.0, 2.0]


def test_train_state_names_what_an_entry_lacks(tmp_path):
    from knonik_torchrl.trainers import TrainState, save_checkpoint

    entry = {k: v for k, v in TrainState().to_dict().items() if k != "rng"}
    with pytest.raises(KnonikError, match=re.escape(
            "x.pt: the 'trainer' entry lacks ['rng'] (found ['best_success',")):
        TrainState.from_dict(entry, where="x.pt")
    with pytest.raises(KnonikError, match=re.escape("the 'trainer' entry is a list")):
        TrainState.from_dict([], where="x.pt")  # type: ignore[arg-type]
    batches = synthetic_batches(n=1)
    train(config(tmp_path, epochs=1), data=TrainData(loader=batches))
    policy_only = save_checkpoint(tmp_path / "policy.pt",
                                  load_policy(tmp_path / "run" / "latest.pt")[0])
    with pytest.raises(KnonikError, match=re.escape(
            f"{str(policy_only)!r} has no 'trainer' entry: it holds a policy only")):
        train(config(tmp_path, epochs=2, resume=str(policy_only)),
              data=TrainData(loader=batches))


@pytest.fixture(scope="module")
def sources(tmp_path_factory, episode_factory):
    import h5py

    root = tmp_path_factory.mktemp("train_sources")
    episodes = [episode_factory(12 + 3 * i, size=16, seed=i) for i in range(3)]
    with h5py.File(root / "task0.hdf5", "w") as f:
        for i, arrays in enumerate(episodes):
            group = f.create_group(f"data/demo_{i}")
            group.attrs["num_samples"] = len(arrays["actions"])
            for key, value in arrays.items():
                group.create_dataset(key, data=value)
    with DatasetWriter(root / "knk") as w:
        for i, arrays in enumerate(episodes):
            w.add_episode(arrays, metadata={"task_id": 0, "demo_id": i})
        w.add_episode(episode_factory(10, size=16, seed=9), metadata={"task_id": 1})
    return root


LOADERS = ["knonik", "robomimic-hdf5", "memmap"]


def loader_source(kind, sources, cache_dir):
    """``(data, loader_kwargs)`` of loader ``kind`` over the module's sources (skips a
    missing robomimic)."""
    if kind == "robomimic-hdf5" and not HAS_ROBOMIMIC:
        pytest.skip("robomimic is not installed (pip install --no-deps robomimic==0.3.0 termcolor)")
    data = sources / "knk" if kind == "knonik" else sources / "task0.hdf5"
    return data, {"cache_dir": str(cache_dir)} if kind == "knonik" else {}


@pytest.mark.parametrize("kind", LOADERS, ids=LOADERS)
def test_each_loader_trains_the_same_policy(kind, sources, tmp_path):
    data, loader_kwargs = loader_source(kind, sources, sources / "cache")
    cfg = config(tmp_path, data=str(data), loader=kind, epochs=1, steps_per_epoch=2,
                 num_workers=0, loader_kwargs=loader_kwargs)
    metrics = train(cfg)
    assert metrics["steps"] == 2 and metrics["loader"]["kind"] == kind
    # one epoch: every step is cold, and the warm part covers none
    assert metrics["batch_fetch_cold_s"] == metrics["batch_fetch_s"]
    assert metrics["batch_fetch_cold_s"]["count"] == 2
    assert metrics["batch_fetch_warm_s"]["count"] == 0
    assert math.isnan(metrics["batch_fetch_warm_s"]["mean"])
    assert metrics["loader"]["windows"] == 12 + 15 + 18  # task 0's steps only
    assert metrics["dataset_bytes"] > 0 and metrics["compression_ratio"] > 0


def test_an_epoch_without_replacement_is_the_samplers_epoch(sources, tmp_path):
    """45 windows in batches of 4: 11 full batches an epoch (the sampler skips the last
    1), not ceil(45 / 4) = 12, which took a batch of the next epoch."""
    kwargs = {"cache_dir": str(sources / "cache"), "without_replacement": True}
    metrics = train(config(tmp_path, data=str(sources / "knk"), loader="knonik", epochs=2,
                           num_workers=0, loader_kwargs=kwargs))
    assert metrics["loader"]["windows"] == 45 and metrics["steps"] == 2 * 11


def test_a_fresh_run_into_an_old_run_dir_starts_a_new_history(tmp_path):
    train(config(tmp_path, epochs=2, steps_per_epoch=1),
          data=TrainData(loader=synthetic_batches()))
    train(config(tmp_path, epochs=1, steps_per_epoch=1),
          data=TrainData(loader=synthetic_batches()))  # not a resume: a new run
    lines = (tmp_path / "run" / "history.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1]  # was [1, 2, 1]


def test_knonik_loader_rejects_hdf5(sources, tmp_path):
    with pytest.raises(KnonikError, match=re.escape("convert it first")):
        train(config(tmp_path, data=str(sources / "task0.hdf5"), loader="knonik"))
    assert not (tmp_path / "run").exists()  # a refused run leaves no empty RUN_DIR
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "notes.txt").write_text("mine")
    with pytest.raises(KnonikError, match=re.escape("convert it first")):
        train(config(tmp_path, data=str(sources / "task0.hdf5"), loader="knonik"))
    assert (tmp_path / "run" / "notes.txt").read_text() == "mine"  # one it did not make stays


class Crash(Exception):
    pass


class CrashingLoader:
    """Forwards a loader (and its position) but raises after ``after`` batches."""

    def __init__(self, loader, after):
        self.loader, self.after = loader, after

    def __iter__(self):
        for i, batch in enumerate(self.loader):
            if i == self.after:
                raise Crash
            yield batch

    def state_dict(self):
        return self.loader.state_dict()

    def load_state_dict(self, state):
        self.loader.load_state_dict(state)

    def close(self):
        self.loader.close()


@pytest.mark.parametrize("kind", LOADERS, ids=LOADERS)
def test_resumed_run_sees_the_batches_it_would_have_seen(kind, sources, tmp_path):
    from knonik_torchrl.trainers.data import open_training_data

    data, loader_kwargs = loader_source(kind, sources, tmp_path / "cache")
    kw = {"data": str(data), "loader": kind, "steps_per_epoch": 4, "num_workers": 0,
          "loader_kwargs": loader_kwargs, "epochs": 3}
    # 4 steps of 4 windows per epoch, a crash in epoch 3: the checkpoint of epoch 2 leaves
    # robomimic mid-way through its second pass over 45 windows, so resuming skips into it.
    opened = open_training_data(kind, data, task=0, batch_size=4, seq_len=5, seed=0,
                                obs_keys=["agentview_rgb", "eye_in_hand_rgb", "joint_states",
                                          "gripper_states"], num_workers=0, **loader_kwargs)
    opened.loader = CrashingLoader(opened.loader, after=10)
    with pytest.raises(Crash):
        train(config(tmp_path, **kw), data=opened)
    opened.close()
    resumed = train(config(tmp_path, resume=str(tmp_path / "run" / "latest.pt"), **kw))
    straight = train(config(tmp_path, out=str(tmp_path / "straight"), **kw))
    assert resumed["loss_curve"] == straight["loss_curve"]
    want = load_policy(tmp_path / "straight" / "latest.pt")[0].state_dict()
    got = load_policy(tmp_path / "run" / "latest.pt")[0].state_dict()
    for key, value in got.items():
        torch.testing.assert_close(value, want[key], msg=key)


def test_written_configs_hold_no_storage_credentials(tmp_path):
    """`knonik train --storage-options` put the key and secret into metrics.json and
    every checkpoint's train_config (TrainConfig.to_dict)."""
    options = {"endpoint_url": "http://127.0.0.1:9000", "key": "AKIA-ID", "secret": "s3cr3t",
               "client_kwargs": {"region_name": "eu-west-1", "aws_session_token": "sess10n-t0ken"}}
    cfg = config(tmp_path, loader_kwargs={"storage_options": options, "cache": "ram"})
    written = cfg.to_dict()
    text = json.dumps(written)
    assert "s3cr3t" not in text and "AKIA-ID" not in text and "sess10n-t0ken" not in text
    assert written["loader_kwargs"]["storage_options"] == {
        "endpoint_url": "http://127.0.0.1:9000", "key": "<redacted>", "secret": "<redacted>",
        "client_kwargs": {"region_name": "eu-west-1", "aws_session_token": "<redacted>"}}
    assert written["loader_kwargs"]["cache"] == "ram"
    assert cfg.loader_kwargs["storage_options"]["secret"] == "s3cr3t"  # the run still has it
