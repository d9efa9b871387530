"""The trainer on a user's own data: quarantine, instructions, schema checks, strict metrics,
resume checks, and the CLI's argument checks (tiny runs; no simulator)."""

from __future__ import annotations

import json
import math
import re
import warnings

import h5py
import numpy as np
import pytest
from test_trainers import TINY, config, synthetic_batches

from knonik_torchrl.cli import main
from knonik_torchrl.errors import (
    EpisodeNotFoundError,
    InvalidArgumentError,
    KnonikError,
    SchemaMismatchError,
)
from knonik_torchrl.format import Dataset, DatasetWriter
from knonik_torchrl.policies import PolicyConfig
from knonik_torchrl.trainers import (
    METRIC_FIELDS,
    InstructionWarning,
    TrainData,
    fit_policy_config,
    load_checkpoint,
    train,
)
from knonik_torchrl.trainers.schema import SourceSchema

LENGTHS = (12, 15, 18)


def own_episode(episode_factory, length, seed, *, action_dim=7):
    """A LIBERO-shaped episode with renamed keys and ``action_dim``-D actions."""
    arrays = episode_factory(length, size=16, seed=seed)
    out = {"obs/front_rgb": arrays["obs/agentview_rgb"],
           "obs/wrist_rgb": arrays["obs/eye_in_hand_rgb"],
           "obs/eef_pos": arrays["obs/ee_pos"],
           "actions": np.resize(arrays["actions"], (length, action_dim))}
    return out


@pytest.fixture(scope="module")
def own(tmp_path_factory, episode_factory):
    """A Knonik dataset and an HDF5 file of 3 episodes with own keys and 4-D actions."""
    root = tmp_path_factory.mktemp("own")
    episodes = [own_episode(episode_factory, n, i, action_dim=4) for i, n in enumerate(LENGTHS)]
    with DatasetWriter(root / "knk") as w:
        for i, arrays in enumerate(episodes):
            w.add_episode(arrays, metadata={"demo_id": f"demo_{i}"})
    with h5py.File(root / "own.hdf5", "w") as f:
        for i, arrays in enumerate(episodes):
            group = f.create_group(f"data/demo_{i}")
            for key, value in arrays.items():
                group.create_dataset(key, data=value)
    return root


OWN = {**TINY, "image_keys": ("front_rgb", "wrist_rgb"), "proprio_keys": ("eef_pos",)}


def libero_dataset(path, episode_factory, metadata=lambda i: {}):
    with DatasetWriter(path) as w:
        for i, n in enumerate(LENGTHS):
            w.add_episode(episode_factory(n, size=16, seed=i), metadata=metadata(i))
    return path


# -- 1. quarantine ----------------------------------------------------------------------
def test_quarantined_episodes_leave_the_epoch_and_the_metrics(tmp_path, episode_factory):
    data = libero_dataset(tmp_path / "ds", episode_factory)
    ds = Dataset(data)
    ds.set_quarantine([0, 2])
    kept = ds.episode(1)
    metrics = train(config(tmp_path, data=str(data), epochs=1, num_workers=0))
    assert metrics["loader"]["windows"] == LENGTHS[1]
    assert metrics["steps"] == math.ceil(LENGTHS[1] / 4)  # one pass over episode 1 only
    assert metrics["dataset_bytes"] == kept.nbytes and metrics["raw_bytes"] == kept.raw_nbytes
    ds.set_quarantine([0, 1, 2])
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            f"dataset {str(data)!r}: every episode is quarantined ([0, 1, 2])")):
        train(config(tmp_path, data=str(data), epochs=1, num_workers=0))


def test_memmap_loader_leaves_quarantined_episodes_out(tmp_path, episode_factory):
    from knonik_torchrl.loaders import read_source_episodes

    data = libero_dataset(tmp_path / "ds", episode_factory)
    Dataset(data).set_quarantine([1])
    got = [len(e["actions"]) for e in read_source_episodes(data)]
    assert got == [LENGTHS[0], LENGTHS[2]]


# -- 2. the data's instruction ---------------------------------------------------------
def _libero_instruction(task):
    from knonik_torchrl.trainers.offline import _task_instruction

    return _task_instruction(task, "libero_object")


def test_the_datas_instruction_wins_over_liberos(tmp_path, episode_factory):
    ours = "stack the red cup on the blue cup"
    data = libero_dataset(tmp_path / "ds", episode_factory,
                          lambda i: {"language_instruction": ours})
    known = _libero_instruction(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(config(tmp_path, data=str(data), epochs=1, steps_per_epoch=1, num_workers=0))
    ckpt = load_checkpoint(tmp_path / "run" / "latest.pt")
    assert ckpt["instructions"][0] == ours
    found = [w for w in caught if issubclass(w.category, InstructionWarning)]
    if known is None:  # no LIBERO here: nothing to disagree with
        assert not found
    else:
        assert len(found) == 1 and f"is {known!r} in LIBERO" in str(found[0].message)
        assert f"carry language_instruction {ours!r}; training on the data's" in str(
            found[0].message)


def test_episodes_that_disagree_give_no_data_instruction(tmp_path, episode_factory):
    data = libero_dataset(tmp_path / "ds", episode_factory,
                          lambda i: {"language_instruction": f"instruction {i % 2}"})
    with pytest.warns(InstructionWarning, match=re.escape(
            "3 of the 3 training episodes carry a language_instruction, with 2 different "
            "values")):
        train(config(tmp_path, data=str(data), epochs=1, steps_per_epoch=1, num_workers=0))
    ckpt = load_checkpoint(tmp_path / "run" / "latest.pt")
    assert ckpt["instructions"][0] == (_libero_instruction(0) or "")


# -- 3. the policy config against the data ---------------------------------------------
SCHEMA = SourceSchema("DS", {"obs/cam": (8, 8, 3), "obs/pos": (3,), "actions": (4,)})


@pytest.mark.parametrize("change, message", [
    ({"image_keys": ("agentview_rgb",)},
     "DS: the policy's image_keys names 'obs/agentview_rgb', which the data does not hold; "
     "its observation keys are ['obs/cam', 'obs/pos']; name the keys to read with "
     "--image-keys K1,K2"),
    ({"proprio_keys": (("joint_states", 7),)},
     "DS: the policy's proprio_keys names 'obs/joint_states', which the data does not hold; "
     "its observation keys are ['obs/cam', 'obs/pos']; name the keys to read with "
     "--proprio-keys K1,K2"),
    ({"proprio_keys": (("pos", 5),)},
     "DS: proprio key 'obs/pos' has dim 3, the policy config says 5"),
    ({"image_keys": ()}, "DS: the BC-Transformer needs at least one camera"),
    ({"image_keys": ("pos",)}, "DS: image key 'obs/pos' has per-step shape (3,), not a camera"),
], ids=["missing-camera", "missing-proprio", "proprio-dim", "no-camera", "not-a-camera"])
def test_policy_config_is_checked_against_the_schema(change, message):
    cfg = PolicyConfig(image_keys=("cam",), proprio_keys=(("pos", 3),)).replace(**change)
    with pytest.raises(SchemaMismatchError, match=re.escape(message)):
        fit_policy_config(cfg, SCHEMA)


def test_action_dim_comes_from_the_data_unless_set():
    cfg = PolicyConfig(image_keys=("obs/cam",), proprio_keys=("pos",))
    assert fit_policy_config(cfg, SCHEMA).action_dim == 4
    with pytest.raises(SchemaMismatchError, match=re.escape(
            "DS: 'actions' has dim 4, the policy config says action_dim=7; drop the override "
            "to take the data's, or pass --policy-set action_dim=4")):
        fit_policy_config(cfg, SCHEMA, given={"action_dim"})


@pytest.mark.parametrize("kind", ["knonik", "memmap"])
def test_own_keys_train_and_mismatches_fail_before_training(kind, own, tmp_path):
    data = own / ("knk" if kind == "knonik" else "own.hdf5")
    metrics = train(config(tmp_path, data=str(data), loader=kind, epochs=1, steps_per_epoch=1,
                           num_workers=0, policy_overrides=OWN))
    pcfg = metrics["policy_config"]
    assert [list(p) for p in pcfg["proprio_keys"]] == [["eef_pos", 3]] and pcfg["action_dim"] == 4
    where = str(data) if kind == "knonik" else f"{data} (demo_0)"
    with pytest.raises(SchemaMismatchError, match=re.escape(
            f"{where}: the policy's image_keys names 'obs/agentview_rgb'")):
        train(config(tmp_path, data=str(data), loader=kind, epochs=1, num_workers=0))


def test_hdf5_loaders_name_the_file_and_the_missing_key(own):
    from knonik_torchrl.loaders import read_source_episodes

    with pytest.raises(KeyError, match=re.escape(
            f"{own / 'own.hdf5'}: /data/demo_0 has no key 'obs/agentview_rgb'; it holds "
            "['actions', 'obs/eef_pos', 'obs/front_rgb', 'obs/wrist_rgb']")):
        next(read_source_episodes(own / "own.hdf5"))
    with pytest.raises(EpisodeNotFoundError, match=re.escape(
            f"{own / 'knk'}: a Knonik dataset, not LIBERO HDF5 files")):
        from knonik_torchrl.loaders import hdf5_files

        hdf5_files(own / "knk")


# -- 10, 11. strict metrics.json, resume checks ---------------------------------------
def test_metrics_json_is_strict_json(tmp_path):
    train(config(tmp_path, epochs=1), data=TrainData(loader=synthetic_batches()))
    text = (tmp_path / "run" / "metrics.json").read_text()

    def refuse(name):
        raise ValueError(f"metrics.json holds {name}")

    on_disk = json.loads(text, parse_constant=refuse)
    assert on_disk["batch_fetch_warm_s"]["count"] == 0
    assert on_disk["batch_fetch_warm_s"]["mean"] is None  # NaN: no warm step
    assert {"stall_threshold_s", "nvml_gpu_util_mean_pct"} <= set(METRIC_FIELDS) <= set(on_disk)


def test_resume_refuses_changed_policy_overrides_and_another_config(tmp_path):
    batches = synthetic_batches()
    train(config(tmp_path, epochs=1), data=TrainData(loader=batches))
    latest = str(tmp_path / "run" / "latest.pt")
    with pytest.raises(KnonikError, match=re.escape(
            f"--resume {latest!r}: the checkpoint's policy differs from this run's in "
            "['embed_size'] (embed_size: checkpoint 16, this run 32)")):
        train(config(tmp_path, epochs=2, resume=latest,
                     policy_overrides={**TINY, "embed_size": 32}),
              data=TrainData(loader=batches))
    with pytest.raises(KnonikError, match=re.escape(
            f"--resume {latest!r}: the checkpoint was trained with --config cpu-small, not "
            "paper; resume with --config cpu-small")):
        train(config(tmp_path, epochs=2, resume=latest, policy="paper"),
              data=TrainData(loader=batches))


class _Interrupted:
    """A loader whose second pass is interrupted (Ctrl-C) after one batch."""

    def __init__(self, batches):
        self.batches, self.passes = batches, 0

    def __len__(self):
        return len(self.batches)

    def __iter__(self):
        self.passes += 1
        for i, batch in enumerate(self.batches):
            if self.passes == 2 and i == 1:
                raise KeyboardInterrupt
            yield batch


def test_an_interrupted_run_is_not_recorded_complete(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        train(config(tmp_path, epochs=3), data=TrainData(loader=_Interrupted(synthetic_batches())))
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["complete"] is False and metrics["epochs"] == 1  # resumed, not skipped
    # the record is the finished epoch's, which a resume continues from: the interrupted
    # epoch's one step made the step arrays disagree with the losses and train time
    assert metrics["steps"] == 3 and metrics["step_time_s"]["count"] == 3
    assert metrics["batch_fetch_s"]["count"] == 3
    arrays = np.load(tmp_path / "run" / "timings.npz")
    assert {k: len(arrays[k]) for k in ("loss", "fetch_s", "step_s", "step_end_s")} == {
        "loss": 3, "fetch_s": 3, "step_s": 3, "step_end_s": 3}
    train(config(tmp_path, epochs=3, resume=str(tmp_path / "run" / "latest.pt")),
          data=TrainData(loader=synthetic_batches()))
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["complete"] is True


def test_evaluation_refuses_actions_libero_cannot_take_before_training(tmp_path):
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "--eval-every: the policy's actions have 4 dims, but LIBERO's robot takes 7")):
        train(config(tmp_path, eval_every=1, eval_rollouts=1,
                     policy_overrides={**TINY, "action_dim": 4}),
              data=TrainData(loader=synthetic_batches()))
    assert not (tmp_path / "run" / "latest.pt").exists()


def test_a_non_finite_loss_stops_training_before_it_is_saved(tmp_path):
    batches = synthetic_batches()
    batches[1]["actions"][0, 0, 0] = float("nan")
    with pytest.raises(KnonikError, match=re.escape(
            "epoch 1: the loss is nan from step 2 of 3 on: a batch holds non-finite values")):
        train(config(tmp_path, epochs=2), data=TrainData(loader=batches))
    assert not (tmp_path / "run" / "latest.pt").exists()


# -- library argument checks -----------------------------------------------------------
def test_library_argument_checks_are_knonik_value_errors():
    from knonik_torchrl.loaders.base import check_positive_int
    from knonik_torchrl.storages.backends import cache_limits
    from knonik_torchrl.storages.budget import ResidencyBudget

    for call in (lambda: check_positive_int(0, "batch_size", where="w", unit="u"),
                 lambda: ResidencyBudget(capacity=0),
                 lambda: cache_limits("mmap", None, "1GB"),
                 lambda: cache_limits("ram", "1GB", None)):
        with pytest.raises(InvalidArgumentError) as info:
            call()
        assert isinstance(info.value, ValueError) and isinstance(info.value, KnonikError)


# -- the CLI ---------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["train", "--epochs", "-1"], "argument --epochs: -1 is not an integer >= 1"),
    (["train", "--steps-per-epoch", "0"], "argument --steps-per-epoch: 0 is not an integer >= 1"),
    (["train", "--batch-size", "0"], "argument --batch-size: 0 is not an integer >= 1"),
    (["train", "--seq-len", "-2"], "argument --seq-len: -2 is not an integer >= 1"),
    (["train", "--lr", "-1"], "argument --lr: -1 is not a finite number > 0"),
    (["train", "--max-active-episodes", "0"], "argument --max-active-episodes: 0 is not"),
    (["train", "--num-workers", "-2"], "argument --num-workers: -2 is not an integer >= 0"),
    (["train", "--task", "-1"], "argument --task: -1 is not an integer >= 0"),
    (["eval", "--checkpoint", "x.pt", "--task", "0", "--rollouts", "0"],
     "argument --rollouts: 0 is not an integer >= 1"),
    (["collect-libero", "--out", "x", "--demos", "-1"], "argument --demos: -1 is not"),
    (["score", "DS", "--workers", "0"], "argument --workers: 0 is not an integer >= 1"),
    (["score", "DS", "--max-idle-steps", "-5"], "argument --max-idle-steps: -5 is not"),
    (["convert", "A", "B", "--workers", "-1"], "argument --workers: -1 is not an integer >= 1"),
    (["convert", "A", "B", "--plan-episodes", "0"], "argument --plan-episodes: 0 is not"),
    (["score", "DS", "--quarantine", "bogus_flag"],
     "argument --quarantine: unknown flag 'bogus_flag'; the flags are task_failed, too_short"),
], ids=lambda v: v[0] if isinstance(v, list) else None)
def test_cli_refuses_impossible_counts(argv, message, capsys):
    if argv[0] == "train":
        argv = [*argv, "--data", "DS", "--out", "RUN"]
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_cli_train_reports_bad_arguments_as_errors(tmp_path, episode_factory, capsys):
    import torch

    data = str(libero_dataset(tmp_path / "ds", episode_factory))
    base = ["train", "--data", data, "--out", str(tmp_path / "run"), "--epochs", "1",
            "--steps-per-epoch", "1", "--no-progress", "--threads", "1"]
    cases = [
        (["--tier-limit", "1GB", "--cache", "mmap"], "tier_limit=1000000000 sizes the "),
        (["--task", "42"], "--task 42 is not a task of the policy, whose task table holds "
                           "tasks 0..9"),
        (["--loader", "robomimic-hdf5"], f"{data}: a Knonik dataset, not LIBERO HDF5 files"),
        (["--policy-set", "action_dim=-3"], "'actions' has dim 7, the policy config says "
                                            "action_dim=-3"),
    ]
    if not torch.cuda.is_available():
        cases.append((["--device", "cuda:7"], "device 'cuda:7' is not available"))
    for extra, message in cases:
        assert main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("knonik train: error: ") and message in err, (extra, err)


def test_cli_train_names_own_keys(own, tmp_path):
    run = tmp_path / "run"
    argv = ["train", "--data", str(own / "knk"), "--out", str(run), "--epochs", "1",
            "--steps-per-epoch", "1", "--batch-size", "2", "--seq-len", "3", "--no-progress",
            "--threads", "1", "--image-keys", "obs/front_rgb,wrist_rgb",
            "--proprio-keys", "eef_pos:3"]
    for key, value in TINY.items():
        if not isinstance(value, tuple):
            argv += ["--policy-set", f"{key}={value}"]
    assert main(argv) == 0
    pcfg = load_checkpoint(run / "latest.pt")["policy_config"]
    assert list(pcfg["image_keys"]) == ["front_rgb", "wrist_rgb"]
    assert [list(p) for p in pcfg["proprio_keys"]] == [["eef_pos", 3]]
    assert pcfg["action_dim"] == 4


def test_cli_score_and_annotate_check_their_inputs(tmp_path, episode_factory, capsys):
    data = str(libero_dataset(tmp_path / "ds", episode_factory))
    assert main(["score", data, "--episodes", "0-99"]) == 2
    assert (f"{data!r} holds episodes 0..2; episodes [3, 4, 5, 6, 7, 8, 9, 10, 11, 12]... are "
            "not in it: pass --episodes within 0-2") in capsys.readouterr().err
    missing = str(tmp_path / "missing.bddl")
    assert main(["annotate", data, "--bddl", missing, "--dry-run"]) == 2
    assert f"--bddl {missing!r}: cannot read it" in capsys.readouterr().err
    other = tmp_path / "notes.txt"
    other.write_text("print('hello')\n")
    assert main(["annotate", data, "--bddl", str(other), "--dry-run"]) == 2
    assert f"--bddl {str(other)!r} is not a BDDL problem" in capsys.readouterr().err


def test_collect_checks_task_ids_before_starting(tmp_path, capsys):
    pytest.importorskip("libero", reason="needs the LIBERO task list (no simulator starts)")
    assert main(["collect-libero", "--tasks", "0-99", "--demos", "1",
                 "--out", str(tmp_path / "col")]) == 2
    assert ("--tasks 99: task_id 99 is out of range for suite 'libero_object': expected "
            "0..9; nothing was collected") in capsys.readouterr().err
    assert not (tmp_path / "col").exists()


# -- 12. convert wording, export demo names --------------------------------------------
def test_convert_summary_says_larger_and_export_keeps_demo_names():
    from knonik_torchrl.envs.convert import ConvertReport, _demo_names

    larger = ConvertReport(episodes=1, raw_bytes=900, encoded_bytes=1000).summary()
    assert "(1.11x larger than raw)" in larger and "smaller" not in larger
    assert "(2.0x smaller than raw)" in ConvertReport(raw_bytes=2000, encoded_bytes=1000).summary()
    resumed = ConvertReport(episodes=0, skipped=4).summary()  # said "0.0x smaller than raw"
    assert "(nothing encoded)" in resumed and "smaller" not in resumed
    names, notes = _demo_names([(0, {"demo_id": "demo_3"}), (1, {"demo_id": 5}), (2, {})])
    assert names == ["demo_3", "demo_5", "demo_2"] and notes == ["", "", ""]


# -- unreadable checkpoints ------------------------------------------------------------
def _tiny_checkpoint(path, **changes):
    """A real checkpoint of a tiny policy (``changes``: PolicyConfig fields)."""
    from knonik_torchrl.policies import BCTransformerPolicy
    from knonik_torchrl.trainers import save_checkpoint

    policy = BCTransformerPolicy(PolicyConfig().replace(**{**TINY, **changes}))
    save_checkpoint(path, policy, train_config={"task": 0})
    return path


@pytest.mark.parametrize("content", [
    b"hello world\n", b"abc", b"junk\n", b'{"a": 1}', b"",
    bytes(np.random.default_rng(0).integers(0, 256, 200, dtype=np.uint8)), "truncated",
], ids=["text", "abc", "junk", "json", "empty", "random-bytes", "truncated-checkpoint"])
def test_every_unreadable_file_is_not_a_readable_checkpoint(content, tmp_path, capsys):
    path = tmp_path / "junk.pt"
    if content == "truncated":
        whole = _tiny_checkpoint(tmp_path / "real.pt").read_bytes()
        content = whole[: len(whole) // 2]
    path.write_bytes(content)
    message = f"{str(path)!r} is not a readable checkpoint ("
    with pytest.raises(KnonikError, match=re.escape(message)):
        load_checkpoint(path)
    assert main(["eval", "--checkpoint", str(path), "--task", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("knonik eval: error: ") and message in err
    assert "pass RUN_DIR/best.pt or RUN_DIR/latest.pt written by `knonik train`" in err


@pytest.mark.parametrize("error", [MemoryError, KeyboardInterrupt])
def test_loading_a_checkpoint_lets_memory_errors_and_interrupts_through(error, tmp_path,
                                                                         monkeypatch):
    import torch

    def load(*args, **kwargs):
        raise error()

    path = tmp_path / "x.pt"
    path.write_bytes(b"x")
    monkeypatch.setattr(torch, "load", load)
    with pytest.raises(error):
        load_checkpoint(path)


# -- evaluation checks before any simulator starts -------------------------------------
@pytest.fixture
def no_simulator(monkeypatch):
    """Fail any attempt to build a LIBERO env: the checks must refuse before one starts."""
    import knonik_torchrl.envs

    def refuse(*args, **kwargs):
        raise AssertionError("a simulator was started")

    monkeypatch.setattr(knonik_torchrl.envs, "make_libero_env", refuse)


PROVIDES = ("it provides cameras agentview_rgb, eye_in_hand_rgb (128x128x3 uint8) and low-dim "
            "keys ee_pos (3), ee_ori (3), ee_states (6), gripper_states (2), joint_states (7). "
            "LIBERO rollouts can only evaluate a policy trained on these observations: train "
            "with --image-keys agentview_rgb,eye_in_hand_rgb and --proprio-keys from the "
            "low-dim keys above, or with --eval-every 0 on your own keys")


@pytest.mark.parametrize("changes, kwargs, error, message", [
    ({"image_keys": ("front_rgb", "agentview_rgb")}, {}, SchemaMismatchError,
     "the policy reads camera key(s) ['front_rgb'], which LIBERO's env does not provide; "
     + PROVIDES),
    ({"image_keys": ("joint_states",), "proprio_keys": (("eef_pos", 3),)}, {},
     SchemaMismatchError, "the policy reads camera key(s) ['joint_states'] and low-dim key(s) "
     "['eef_pos'], which LIBERO's env does not provide; " + PROVIDES),
    ({"proprio_keys": (("joint_states", 6),)}, {}, SchemaMismatchError,
     "the policy reads low-dim key 'joint_states' with dim 6, but LIBERO's env gives 7; "
     + PROVIDES),
    ({"image_size": None}, {"camera_size": 64}, InvalidArgumentError,
     "the policy has no image_size, so its image encoders take 128x128 frames, but the "
     "cameras would render 64x64; evaluate with --camera-size 128"),
    ({}, {"policy_task": 10}, InvalidArgumentError,
     "policy task 10 is not in the policy's task table, which holds tasks 0..9; pass "
     "policy_task=0..9"),
    ({"action_dim": 4}, {}, InvalidArgumentError,
     "the policy's actions have 4 dims, but LIBERO's robot takes 7"),
], ids=["camera", "camera-and-low-dim", "low-dim-dim", "camera-size", "policy-task",
        "action-dim"])
def test_evaluate_refuses_what_the_env_cannot_run_before_a_simulator(
        changes, kwargs, error, message, no_simulator):
    from knonik_torchrl.policies import BCTransformerPolicy
    from knonik_torchrl.trainers import evaluate

    policy = BCTransformerPolicy(PolicyConfig().replace(**{**TINY, **changes}))
    with pytest.raises(error, match=re.escape(f"the policy: {message}")):
        evaluate(policy, 0, rollouts=1, max_steps=1, progress=False, **kwargs)


@pytest.mark.parametrize("argv, message", [
    (["--task", "12"], "task_id 12 is out of range for suite 'libero_object': expected 0..9; "
                       "LIBERO rollouts need a task of the suite: pass --task and --suite "
                       "accordingly"),
    (["--task", "0", "--suite", "libero_nope"], "unknown LIBERO suite 'libero_nope'; expected "
                                                "one of ["),
], ids=["task", "suite"])
def test_cli_eval_refuses_a_task_libero_lacks_before_a_simulator(argv, message, tmp_path,
                                                                 no_simulator, capsys):
    pytest.importorskip("libero", reason="needs the LIBERO task list (no simulator starts)")
    ckpt = str(_tiny_checkpoint(tmp_path / "best.pt"))
    assert main(["eval", "--checkpoint", ckpt, *argv, "--rollouts", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"knonik eval: error: {ckpt}: ") and message in err, err


def test_cli_eval_refuses_a_checkpoint_on_own_keys_before_a_simulator(tmp_path, no_simulator,
                                                                      capsys):
    ckpt = str(_tiny_checkpoint(tmp_path / "best.pt", image_keys=("front_rgb",)))
    assert main(["eval", "--checkpoint", ckpt, "--task", "0", "--rollouts", "1",
                 "--camera-size", "32", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert (f"knonik eval: error: {ckpt}: the policy reads camera key(s) ['front_rgb'], which "
            "LIBERO's env does not provide; it provides cameras agentview_rgb, eye_in_hand_rgb "
            "(32x32x3 uint8)") in err


def test_train_refuses_to_evaluate_own_keys_before_training(tmp_path, no_simulator):
    with pytest.raises(SchemaMismatchError, match=re.escape(
            "--eval-every: the policy reads camera key(s) ['front_rgb'], which LIBERO's env "
            "does not provide; " + PROVIDES)):
        train(config(tmp_path, eval_every=1, eval_rollouts=1,
                     policy_overrides={**TINY, "image_keys": ("front_rgb",)}),
              data=TrainData(loader=synthetic_batches()))
    assert not (tmp_path / "run" / "latest.pt").exists()
    # without evaluation the same policy trains on its own keys
    batches = synthetic_batches()
    for batch in batches:
        batch["obs", "front_rgb"] = batch["obs"].pop("agentview_rgb")
    train(config(tmp_path, epochs=1, policy_overrides={**TINY, "image_keys": ("front_rgb",)}),
          data=TrainData(loader=batches))
    assert (tmp_path / "run" / "latest.pt").exists()


def test_train_refuses_to_evaluate_a_suite_libero_lacks_before_training(tmp_path, no_simulator):
    pytest.importorskip("libero", reason="needs the LIBERO task list (no simulator starts)")
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "--eval-every: unknown LIBERO suite 'libero_nope'; expected one of [")):
        train(config(tmp_path, eval_every=1, eval_rollouts=1, suite="libero_nope"),
              data=TrainData(loader=synthetic_batches()))
    assert not (tmp_path / "run" / "latest.pt").exists()
