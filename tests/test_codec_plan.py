"""Codec plans: chosen once per dataset on sample episodes, recorded, reused, overridable."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import numpy as np
import pytest
from fake_codecs import NotLossless

from knonik_torchrl.envs import hdf5
from knonik_torchrl.envs.codec_plan import (
    parse_codec_plan,
    plan_conversion,
    plan_from_dataset,
    plan_rates,
    sample_indices,
)
from knonik_torchrl.envs.convert import convert
from knonik_torchrl.errors import CodecError, InvalidArgumentError, UnknownCodecError
from knonik_torchrl.format import ArraySpec, Dataset, DatasetWriter, get_preset, stream_kind
from knonik_torchrl.format import presets as presets_module
from knonik_torchrl.format.codecs import FFV1, X264, X264RGB, Bytes, Zstd
from knonik_torchrl.format.presets import (
    CodecPlan,
    Preset,
    StreamPolicy,
    choose_plan,
    register_preset,
)
from knonik_torchrl.format.rates import stream_psnr, with_crf

CAMS = ("obs/agentview_rgb", "obs/eye_in_hand_rgb")
RGB = ArraySpec("uint8", (8, 16, 16, 3))


# -- choosing a plan (pure) -----------------------------------------------------------------
def test_choose_plan_takes_the_most_frequent_winner_and_breaks_ties_by_order():
    lossless = get_preset("lossless")
    ycocg, ffv1, zstd = lossless.rgb.candidates[0], (FFV1(),), (Bytes(), Zstd(19))
    won = [
        {
            "a": (RGB, ffv1),
            "b": (RGB, zstd),
            "x": (ArraySpec("float64", (8, 7)), (Bytes(), Zstd(19))),
        },
        {"a": (RGB, ycocg), "b": (RGB, ffv1)},
        {"a": (RGB, ffv1), "b": (RGB, ycocg)},
    ]
    plan = choose_plan(lossless, won, sample=["e0", "e1", "e2"])
    assert plan.chains == {"a": ffv1, "b": ycocg}  # b: a three-way tie goes to the first listed
    assert "x" not in plan.chains  # low-dim keys keep their per-episode choice
    assert plan.votes["a"] == {"ffv1(level=3)": 2, "ycocg_x264(preset=veryslow)": 1}
    assert plan.source == "sample" and plan.sample == ("e0", "e1", "e2")
    assert plan.describe().splitlines()[0] == "a: ffv1(level=3) (won 2 of 3 sample episodes)"
    # a policy that does not search has nothing to plan
    assert choose_plan(get_preset("lossy"), [{"a": (RGB, (X264(),))}]).chains == {}


def test_sample_is_spread_over_the_jobs():
    assert sample_indices(50, 3) == [8, 25, 41]
    assert sample_indices(3, 5) == [0, 1, 2]
    assert all(len(set(sample_indices(n, k))) == min(n, k) for n in range(1, 30) for k in range(6))


# -- a preset with a plan -------------------------------------------------------------------
def test_planned_preset_encodes_the_plan_first_and_round_trips_as_json():
    plan = CodecPlan.from_chains({"cam": ["ffv1"]})
    planned = get_preset("lossless").with_plan(plan)
    policy = planned.policy_for("cam", RGB)
    assert policy.select == "first" and policy.candidates[0] == (FFV1(),)
    assert set(policy.candidates) == set(get_preset("lossless").rgb.candidates)
    assert planned.policy_for("other", RGB) is planned.rgb  # unplanned keys search as before
    assert Preset.from_json(json.loads(json.dumps(planned.to_json()))) == planned
    frames = np.random.default_rng(0).integers(0, 255, RGB.shape, dtype=np.uint8)
    chain, _ = policy.encode("cam", frames)
    assert chain == (FFV1(),)
    assert not planned.policy_for("cam", RGB).searches and get_preset("lossless").searches
    assert not get_preset("lossless-fast").searches  # one candidate per image stream


def test_planned_chain_that_fails_falls_back_to_the_candidates_in_order():
    candidates = StreamPolicy(((X264RGB(preset="ultrafast"),), (FFV1(),)))
    policy = candidates.planned("cam", (NotLossless(),))
    frames = np.random.default_rng(1).integers(0, 255, RGB.shape, dtype=np.uint8)
    chain, _ = policy.encode("cam", frames)
    assert chain == (X264RGB(preset="ultrafast"),)


def test_plan_errors():
    with pytest.raises(
        CodecError,
        match=re.escape(
            "preset 'lossless': the codec plan gives key 'cam' the lossy chain x264(crf=18.0,"
        ),
    ):
        get_preset("lossless").with_plan(CodecPlan.from_chains({"cam": ["x264"]}))
    lossy_plan = get_preset("lossy").with_plan(CodecPlan.from_chains({"d": ["x264"]}))
    with pytest.raises(
        CodecError,
        match=re.escape("key 'd': the codec plan's chain x264(crf=18.0,"),
    ):
        lossy_plan.policy_for("d", ArraySpec("uint16", (4, 16, 16)))  # depth stays exact
    with pytest.raises(
        CodecError, match=re.escape("codec plan: key 'cam': expected a list of codecs")
    ):
        CodecPlan.from_chains({"cam": 3})
    with pytest.raises(UnknownCodecError, match=re.escape("unknown codec 'h266'")):
        CodecPlan.from_chains({"cam": ["h266"]})
    with pytest.raises(CodecError, match=re.escape("CodecPlan.source must be one of")):
        CodecPlan({}, source="guess")


def test_parse_codec_plan(tmp_path):
    assert parse_codec_plan("auto") == "auto"
    path = tmp_path / "plan.json"
    path.write_text('{"obs/agentview_rgb": ["ffv1"]}')
    assert parse_codec_plan(str(path)) == {"obs/agentview_rgb": ["ffv1"]}
    with pytest.raises(
        ValueError, match=re.escape("--codec-plan 'fastest': expected auto or search")
    ):
        parse_codec_plan("fastest")
    with pytest.raises(ValueError, match=re.escape("--codec-plan: not valid JSON")):
        parse_codec_plan("{nope")
    path.write_text("[1]")
    with pytest.raises(
        ValueError,
        match=re.escape(f"--codec-plan file {str(path)!r}: expected a JSON object mapping keys"),
    ):
        parse_codec_plan(str(path))


# -- conversion -----------------------------------------------------------------------------
def _write_task(root, name, episodes):
    demos = {
        f"demo_{i}": (ep, {"num_samples": np.int64(len(ep["actions"]))})
        for i, ep in enumerate(episodes)
    }
    root.mkdir(parents=True, exist_ok=True)
    hdf5.write_demos(root / f"{name}_demo.hdf5", demos, file_attrs={"task_name": name})


@pytest.fixture(scope="module")
def sources(tmp_path_factory, episode_factory):
    """``one``: task_a (3 demos); ``two``: the same file and task_b (2 demos)."""
    root = tmp_path_factory.mktemp("plan_src")
    _write_task(root / "one", "task_a", [episode_factory(10, seed=s) for s in (1, 2, 3)])
    shutil.copytree(root / "one", root / "two")
    _write_task(root / "two", "task_b", [episode_factory(10, seed=s) for s in (4, 5)])
    return root


@pytest.fixture()
def image_encodes(monkeypatch):
    """Counts image-stream encodes, by key kind (all conversions here run in-process)."""
    calls: list[str] = []
    real = presets_module.encode_chain

    def counting(chain, array):
        if stream_kind(ArraySpec.of(array)) == "rgb":
            calls.append(chain[0].name)
        return real(chain, array)

    monkeypatch.setattr(presets_module, "encode_chain", counting)
    return calls


def _assert_exact(ds, src_dir):
    for i in range(len(ds)):
        m = ds.episode(i).metadata
        want = hdf5.read_demo(src_dir / m["source_file"], m["hdf5_demo"])
        got = ds.read_episode(i)
        assert all(got[k].tobytes() == want[k].tobytes() for k in want), i


def test_auto_plans_on_a_sample_then_encodes_each_stream_once(sources, tmp_path, image_encodes):
    src = sources / "two"
    search = convert(src, tmp_path / "search", codec_plan="search", progress=False)
    n_candidates = len(get_preset("lossless").rgb.candidates)
    assert search.codec_plan is None and len(image_encodes) == 5 * 2 * n_candidates
    image_encodes.clear()
    report = convert(src, tmp_path / "auto", plan_episodes=2, progress=False)
    assert len(image_encodes) == 2 * 2 * n_candidates + 3 * 2  # sample searched, rest once
    ds, ref = Dataset(tmp_path / "auto"), Dataset(tmp_path / "search")
    plan = CodecPlan.from_json(report.codec_plan)
    assert plan.source == "sample" and set(plan.chains) == set(CAMS)
    assert plan.sample == ("task_a_demo.hdf5:demo_1", "task_b_demo.hdf5:demo_0")  # jobs 1, 3
    for i in range(len(ds)):  # the sample as searched, every other episode as planned
        want = (
            ref.episode(i).codecs
            if i in (1, 3)
            else {k: [c.name for c in plan.chains[k]] for k in CAMS}
        )
        assert {k: ds.episode(i).codecs[k] for k in CAMS} == {k: want[k] for k in CAMS}, i
        assert ds.episode(i).nbytes >= ref.episode(i).nbytes  # the search is the smallest
    # the plan is what the search picked most often on the sample
    won = [{k: (b.spec, b.chain()) for k, b in ref.read_header(i).blobs.items()} for i in (1, 3)]
    assert plan.chains == choose_plan(get_preset("lossless"), won).chains
    _assert_exact(ds, src)
    assert ds.preset == "lossless"
    recorded = DatasetWriter(tmp_path / "auto", preset=None, append=True).preset
    assert recorded.plan == plan  # the manifest records the plan (preset_config.codec_plan)


def test_resume_and_append_reuse_the_recorded_plan(sources, tmp_path, image_encodes):
    first = convert(sources / "one", tmp_path / "ds", plan_episodes=1, progress=False)
    image_encodes.clear()
    more = convert(sources / "two", tmp_path / "ds", plan_episodes=1, progress=False)
    assert more.skipped == 3 and more.episodes == 2
    assert len(image_encodes) == 2 * 2  # no new search: the recorded plan, one encode each
    assert more.codec_plan == first.codec_plan
    ds = Dataset(tmp_path / "ds")
    chains = CodecPlan.from_json(first.codec_plan).chains
    for i in (3, 4):
        assert {k: ds.episode(i).codecs[k] for k in CAMS} == {
            k: [c.name for c in chains[k]] for k in CAMS
        }
    _assert_exact(ds, sources / "two")


def _tree(root):
    return {
        f.name: f.read_bytes() for f in [root / "manifest.json", *(root / "episodes").iterdir()]
    }


def test_interrupted_auto_conversion_resumes_to_the_same_bytes(
    tmp_path, monkeypatch, episode_factory
):
    noisy = episode_factory(10, seed=3)  # noise: zstd wins its search, x264rgb the others'
    rng = np.random.default_rng(0)
    for key in CAMS:
        noisy[key] = rng.integers(0, 256, noisy[key].shape, dtype=np.uint8)
    _write_task(
        tmp_path / "src",
        "task_a",
        [episode_factory(10, seed=1), episode_factory(10, seed=2), noisy],
    )
    whole = convert(tmp_path / "src", tmp_path / "whole", plan_episodes=2, progress=False)
    plan = CodecPlan.from_json(whole.codec_plan)  # sample: episodes 0 and 2, a tie per key
    assert Dataset(tmp_path / "whole").episode(2).codecs["obs/agentview_rgb"] != [
        c.name for c in plan.chains["obs/agentview_rgb"]
    ]
    commit, calls = DatasetWriter.add_encoded, []

    def killed_after_one(self, encoded, **kw):
        if calls:
            raise KeyboardInterrupt  # the driver dies after the first commit
        calls.append(1)
        return commit(self, encoded, **kw)

    monkeypatch.setattr(DatasetWriter, "add_encoded", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        convert(tmp_path / "src", tmp_path / "ds", plan_episodes=2, progress=False)
    monkeypatch.undo()
    assert len(Dataset(tmp_path / "ds")) == 1
    report = convert(tmp_path / "src", tmp_path / "ds", plan_episodes=2, progress=False)
    assert (report.episodes, report.skipped) == (2, 1)
    assert _tree(tmp_path / "ds") == _tree(tmp_path / "whole")  # sample episode 2 searched


def test_append_to_a_searched_dataset_follows_its_episodes(sources, tmp_path, image_encodes):
    convert(sources / "one", tmp_path / "ds", codec_plan="search", progress=False)
    ds = Dataset(tmp_path / "ds")
    expected = plan_from_dataset(ds, get_preset("lossless"))
    assert expected.source == "dataset" and set(expected.chains) == set(CAMS)
    for key, chain in expected.chains.items():  # the chain most of its episodes use
        names = [ds.episode(i).codecs[key] for i in range(len(ds))]
        assert max(names, key=names.count) == [c.name for c in chain]
    image_encodes.clear()
    report = convert(sources / "two", tmp_path / "ds", progress=False)
    assert len(image_encodes) == 2 * 2 and report.codec_plan == expected.to_json()


def test_user_plan_and_cli(sources, tmp_path, capsys):
    from knonik_torchrl.cli import main

    plan = {"obs/agentview_rgb": ["ffv1"], "obs/eye_in_hand_rgb": [{"name": "x264rgb"}]}
    code = main(
        ["convert", str(sources / "one"), str(tmp_path / "ds"), "--codec-plan", json.dumps(plan)]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "codec plan (user):\n  obs/agentview_rgb: ffv1(level=3)" in out
    ds = Dataset(tmp_path / "ds")
    assert {ds.episode(i).codecs["obs/agentview_rgb"][0] for i in range(len(ds))} == {"ffv1"}
    assert {ds.episode(i).codecs["obs/eye_in_hand_rgb"][0] for i in range(len(ds))} == {"x264rgb"}
    assert DatasetWriter(tmp_path / "ds", preset=None, append=True).preset.plan.chains[
        "obs/eye_in_hand_rgb"
    ] == (X264RGB(),)
    _assert_exact(ds, sources / "one")
    with pytest.raises(CodecError, match=re.escape("the codec plan gives key 'obs/agentview_rgb'")):
        convert(
            sources / "one",
            tmp_path / "bad",
            codec_plan={"obs/agentview_rgb": ["x264"]},
            progress=False,
        )
    assert not (tmp_path / "bad").exists()  # refused before anything is written
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "codec plan: key(s) ['obs/agentview'] are not in the data (")):  # a typo
        convert(sources / "one", tmp_path / "bad", codec_plan={"obs/agentview": ["ffv1"]},
                progress=False)  # fmt: skip
    assert not (tmp_path / "bad").exists()
    # a lossy preset still stores non-camera keys exactly: a lossy chain for one was
    # refused only at encode, after the new destination had recorded the plan (so every
    # later run, --codec-plan auto included, failed on it)
    with pytest.raises(InvalidArgumentError, match=re.escape(
            "codec plan: key 'actions': the codec plan's chain x264(crf=18.0,")) as info:
        convert(sources / "one", tmp_path / "bad", preset="lossy",
                codec_plan={"actions": ["x264"]}, progress=False)  # fmt: skip
    assert "every preset stores it bit-exact; nothing was written" in str(info.value)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit):  # a usage error, before any work
        main(["convert", str(sources / "one"), str(tmp_path / "bad"), "--codec-plan", "fast"])
    assert "argument --codec-plan: --codec-plan 'fast': expected auto or search" in (
        capsys.readouterr().err
    )


# -- rate plans (a lossy preset with a psnr_target) -------------------------------------------
@pytest.fixture(scope="module")
def rated():
    """``lossy`` with a target the synthetic frames reach (about 36 dB at crf 23.5)."""
    lossy = get_preset("lossy")
    return register_preset(dataclasses.replace(lossy, name="test_rates", psnr_target=36.0))


def _camera_psnrs(ds, src_dir, episodes):
    out = []
    for i in episodes:
        m = ds.episode(i).metadata
        want = hdf5.read_demo(src_dir / m["source_file"], m["hdf5_demo"])
        got = ds.read_episode(i)
        out += [stream_psnr(want[k], got[k]) for k in CAMS]
    return out


def test_lossy_auto_plan_allocates_a_crf_per_camera(sources, tmp_path, image_encodes, rated):
    src = sources / "two"
    report = convert(src, tmp_path / "auto", preset="test_rates", plan_episodes=2, progress=False)
    plan = CodecPlan.from_json(report.codec_plan)
    assert plan.source == "sample" and set(plan.rate_keys) == set(CAMS) and not plan.votes
    assert plan.sample == ("task_a_demo.hdf5:demo_1", "task_b_demo.hdf5:demo_0")
    base = rated.rgb.candidates[0]
    crfs = {k: plan.chains[k][0].crf for k in CAMS}
    assert plan.chains == {k: with_crf(base, crfs[k]) for k in CAMS}
    assert plan.rates["target_psnr_db"] == 36.0 and plan.rates["mean_psnr_db"] >= 36.0
    # the sample was read once with raw cameras, then only the other 3 episodes encoded
    assert sorted(image_encodes) == ["bytes"] * 4 + ["x264"] * 6
    ds = Dataset(tmp_path / "auto")
    for i in range(len(ds)):  # every episode, the sample's too, coded with the plan
        assert {k: ds.read_header(i).blobs[k].chain() for k in CAMS} == plan.chains, i
    # the recorded mean PSNR is the sample's, as stored
    sample_psnr = _camera_psnrs(ds, src, (1, 3))
    assert np.mean(sample_psnr) == pytest.approx(plan.rates["mean_psnr_db"])
    assert "mean camera PSNR" in report.summary() and "allocated:" in report.summary()
    # the sample's stored blobs are what encoding with the plan gives (a user plan here)
    convert(src, tmp_path / "user", preset="test_rates", codec_plan=report.codec_plan["chains"],
            progress=False)  # fmt: skip
    tree = {k: v for k, v in _tree(tmp_path / "auto").items() if k != "manifest.json"}
    assert tree == {k: v for k, v in _tree(tmp_path / "user").items() if k != "manifest.json"}
    recorded = DatasetWriter(tmp_path / "auto", preset=None, append=True).preset
    assert recorded.plan == plan and recorded.psnr_target == 36.0
    # plan_rates on the same sample episodes in memory is the same plan
    names = (("task_a", "demo_1"), ("task_b", "demo_0"))
    sample = [hdf5.read_demo(src / f"{task}_demo.hdf5", demo) for task, demo in names]
    assert plan_rates(rated, sample).chains == plan.chains


def test_interrupted_lossy_conversion_resumes_to_the_same_bytes(
    tmp_path, monkeypatch, episode_factory, rated
):
    _write_task(tmp_path / "src", "task_a", [episode_factory(6, seed=s) for s in (1, 2, 3)])
    convert(tmp_path / "src", tmp_path / "whole", preset="test_rates", plan_episodes=2,
            progress=False)  # fmt: skip
    commit, calls = DatasetWriter.add_encoded, []

    def killed_after_one(self, encoded, **kw):
        if calls:
            raise KeyboardInterrupt  # the driver dies after the first (sample) commit
        calls.append(1)
        return commit(self, encoded, **kw)

    monkeypatch.setattr(DatasetWriter, "add_encoded", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        convert(tmp_path / "src", tmp_path / "ds", preset="test_rates", plan_episodes=2,
                progress=False)  # fmt: skip
    monkeypatch.undo()
    report = convert(tmp_path / "src", tmp_path / "ds", preset="test_rates", plan_episodes=2,
                     progress=False)  # fmt: skip
    assert (report.episodes, report.skipped) == (2, 1)
    assert _tree(tmp_path / "ds") == _tree(tmp_path / "whole")  # sample episode 2 as planned


def test_lossy_without_a_plan_keeps_the_preset_crf(sources, tmp_path, image_encodes, rated):
    """Writers without a plan (DatasetWriter, online storages, ``search``, appending to a
    dataset written without one) code every camera with the preset's own chain."""
    base = rated.rgb.candidates[0]
    ep = hdf5.read_demo(sources / "one" / "task_a_demo.hdf5", "demo_0")
    with DatasetWriter(tmp_path / "w", preset="test_rates") as w:
        w.add_episode(ep)
    assert {k: Dataset(tmp_path / "w").read_header(0).blobs[k].chain() for k in CAMS} == {
        k: base for k in CAMS
    }
    image_encodes.clear()
    report = convert(sources / "one", tmp_path / "w", preset="test_rates", progress=False)
    assert CodecPlan.from_json(report.codec_plan).chains == {}  # its episodes' chains
    assert sorted(image_encodes) == ["x264"] * 6  # no sample searched
    searched = convert(sources / "one", tmp_path / "s", preset="test_rates", codec_plan="search",
                       progress=False)  # fmt: skip
    ds = Dataset(tmp_path / "s")
    assert searched.codec_plan is None
    assert {ds.read_header(i).blobs[k].chain() for i in range(3) for k in CAMS} == {base}
    assert get_preset("lossy").psnr_target is not None and not get_preset("lossless").allocates


def test_mixed_preset_votes_on_searched_keys_and_allocates_the_rest(sources, tmp_path, rated):
    eye = StreamPolicy(((FFV1(),), (Bytes(), Zstd(19))))
    mixed = register_preset(
        dataclasses.replace(rated, name="test_rates_mixed", keys={CAMS[1]: eye})
    )
    report = convert(sources / "one", tmp_path / "m", preset=mixed.name, plan_episodes=2,
                     progress=False)  # fmt: skip
    plan = CodecPlan.from_json(report.codec_plan)
    assert plan.rate_keys == (CAMS[0],) and set(plan.votes) == {CAMS[1]}
    assert plan.chains[CAMS[1]] in eye.candidates
    ds = Dataset(tmp_path / "m")
    for i in range(len(ds)):  # the sample (0, 2) searched the eye camera, at the planned crf
        assert ds.read_header(i).blobs[CAMS[0]].chain() == plan.chains[CAMS[0]], i
    # resuming: the sample's episodes search the eye camera again, agentview at its crf
    recorded = DatasetWriter(tmp_path / "m", preset=None, append=True).preset
    jobs = [(f"task_a_demo.hdf5:demo_{d}",) for d in range(3)]
    run = plan_conversion(None, jobs, mixed, recorded=recorded, label=lambda job: job[0])
    assert run.searched == frozenset({0, 2}) and run.preset.plan == plan
    assert run.base.plan.chains == {CAMS[0]: plan.chains[CAMS[0]]}


def test_lossy_without_cameras_reuses_the_sample_read_and_refuses_bad_targets(
    tmp_path, episode_factory, image_encodes, rated
):
    eps = [episode_factory(6, seed=s) for s in (1, 2)]
    for ep in eps:
        for key in CAMS:
            del ep[key]
    _write_task(tmp_path / "src", "task_a", eps)
    report = convert(tmp_path / "src", tmp_path / "auto", preset="test_rates", progress=False)
    convert(tmp_path / "src", tmp_path / "search", preset="test_rates", codec_plan="search",
            progress=False)  # fmt: skip
    assert report.codec_plan is None and image_encodes == []
    tree = {k: v for k, v in _tree(tmp_path / "auto").items() if k != "manifest.json"}
    assert tree == {k: v for k, v in _tree(tmp_path / "search").items() if k != "manifest.json"}
    with pytest.raises(
        CodecError,
        match=re.escape(
            "preset 'test_rates': psnr_target must be a positive number of dB (e.g. 39.25) "
            "or None, got nan"
        ),
    ):
        dataclasses.replace(rated, psnr_target=float("nan"))
    with pytest.raises(CodecError, match=re.escape("psnr_floor must be a positive number")):
        dataclasses.replace(rated, psnr_floor="35")
