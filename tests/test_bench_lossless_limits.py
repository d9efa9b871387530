"""benchmarks/bench_lossless_limits.py runs clean on a small LIBERO-layout source."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from knonik_torchrl.envs import hdf5

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_lossless_limits.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_lossless_limits", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_lossless_limits_measures_b_frames_and_a_reference_bank(tmp_path, episode_factory):
    # every demo is the same episode, so the bank's first frames are every stream's own
    episode = episode_factory(length=12, size=32, seed=0)
    for name in ("a_demo.hdf5", "b_demo.hdf5"):
        hdf5.write_demos(tmp_path / "src" / name,
                         {f"demo_{i}": (episode, {"num_samples": 12}) for i in range(2)})
    out = tmp_path / "limits.json"
    bench = _load()
    assert bench.main(["--data", str(tmp_path / "src"), "--episodes", "2", "--plan-episodes", "2",
                       "--jxl-streams", "0", "--codecs-json", str(tmp_path / "none.json"),
                       "--out", str(out)]) == 0  # fmt: skip
    report = json.loads(out.read_text())
    rows = list(report["b_frames"].values())
    assert rows[0]["bytes"] == rows[1]["bytes"]  # qp 0: the B-frame options change nothing
    assert rows[0]["reordered_packets"] == rows[1]["reordered_packets"] == 0
    assert rows[2]["reordered_packets"] > 0  # the same options at qp 1 do give B-frames
    bank = report["reference_bank"]
    assert sorted(bank) == ["obs/agentview_rgb", "obs/eye_in_hand_rgb"]
    for row in bank.values():  # decoded bit-exact (checked inside), first frame now a P-frame
        assert row["bank_frames"] == 2 and row["with_bank_bytes"] < row["alone_bytes"]
    total = report["reference_bank_total"]
    assert total["net_saving_bytes"] == total["gross_saving_bytes"] - total["bank_bytes"]
    assert total["projection"] is None  # no bench_codecs result for these episodes
    assert report["jpeg_xl_differences"] == {"skipped": "--jxl-streams 0"}
