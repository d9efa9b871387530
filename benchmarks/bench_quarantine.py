"""Quarantine benchmark: train on scripted LIBERO-Object demos plus deliberately
corrupted copies, without and with the Score Agent's quarantine, and compare success.

1. ``--clean`` (a Knonik dataset of real scripted demos; default task 0's 20 lossless
   demos) is copied and corrupted copies are appended
   (:data:`knonik_torchrl.study.quarantine.CORRUPTION_PLAN`: failed episodes cut
   before the grasp, jittered actions, a frozen camera, a NaN run in the joint states).
2. ``score_dataset(..., write=True)`` writes the quarantine list; arm A is a copy with
   the list cleared (every episode trained on), arm B the scored dataset (the
   quarantined episodes hidden by ``KnonikStorage``'s default).
3. Both arms train with one config, seed and sampler (``knonik_torchrl.trainers.train``,
   the study's ``cpu`` scale with ``--epochs``/``--steps-per-epoch``/``--batch-size``),
   then ``evaluate`` rolls each checkpoint out in the real LIBERO env.
4. Success rates get Wilson 95% intervals and the study's overlap rule
   (:func:`knonik_torchrl.study.compare.compare_rates`).

Usage::

    MUJOCO_GL=egl python benchmarks/bench_quarantine.py            # ~15 min on one core

Prints a table and writes JSON (machine description, exact command) to
``benchmarks/results/bench_quarantine.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from typing import Any

from knonik_torchrl.study.compare import compare_rates
from knonik_torchrl.study.protocol import get_protocol
from knonik_torchrl.study.quarantine import CORRUPTION_PLAN, build_corrupted, make_arms

HERE = os.path.dirname(os.path.abspath(__file__))
ARMS = (("A", "without quarantine"), ("B", "with quarantine"))


def machine() -> dict[str, Any]:
    from knonik_torchrl.machine import describe_machine

    return describe_machine(device="cpu")


def visible_episodes(path: str, task: int) -> list[int]:
    """The episode ids the trainer's Knonik storage yields for ``task`` (its own selection)."""
    from knonik_torchrl.storages import KnonikStorage, episodes_where

    st = KnonikStorage(path, episodes=episodes_where(path, task_id=task), keys=["actions"])
    try:
        return [int(i) for i in st.episode_ids]
    finally:
        st.close()


def run_arm(name: str, data: str, out: str, args: argparse.Namespace) -> dict[str, Any]:
    from knonik_torchrl.trainers import TrainConfig, evaluate, train

    p = get_protocol("cpu", epochs=args.epochs, steps_per_epoch=args.steps_per_epoch,
                     batch_size=args.batch_size)
    cfg = TrainConfig(data=data, task=args.task, out=out, policy=p.policy, seed=args.seed,
                      loader="knonik", epochs=p.epochs, steps_per_epoch=p.steps_per_epoch,
                      batch_size=p.batch_size, seq_len=p.seq_len, eval_every=0,
                      num_threads=args.threads, device="cpu", progress=False)
    t = time.perf_counter()
    metrics = train(cfg)
    train_s = time.perf_counter() - t
    ckpt = os.path.join(out, "best.pt")
    t = time.perf_counter()
    error = None
    try:
        res = evaluate(ckpt, args.task, rollouts=args.rollouts, seed=args.seed,
                       max_steps=args.max_steps, workers=1, progress=False)
        succ, n, lengths = res.successes, res.n, [r.length for r in res.rollouts]
    except Exception as e:  # a policy with non-finite weights cannot act: 0 successes
        error = f"{type(e).__name__}: {e}"
        succ, n, lengths = 0, args.rollouts, []
    eval_s = time.perf_counter() - t
    loss = metrics.get("final_loss")
    return {
        "arm": name, "data": data, "episodes": visible_episodes(data, args.task),
        "final_loss": loss, "loss_finite": loss is not None and math.isfinite(loss),
        "loss_curve": metrics.get("loss_curve"), "steps": metrics.get("steps"),
        "successes": succ, "rollouts": n, "rollout_lengths": lengths, "eval_error": error,
        "train_s": train_s, "eval_s": eval_s,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clean", default="runs/long/lossless",
                    help="Knonik dataset of clean scripted demos (read only; copied)")
    ap.add_argument("--task", type=int, default=0, help="LIBERO-Object task id")
    ap.add_argument("--work", default="runs/bench_quarantine", help="scratch directory")
    ap.add_argument("--seed", type=int, default=0, help="training, sampler and eval seed")
    ap.add_argument("--fault-seed", type=int, default=0, help="which demos are corrupted")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--steps-per-epoch", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--rollouts", type=int, default=10, help="rollouts per arm")
    ap.add_argument("--max-steps", type=int, default=150, help="rollout step limit")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--workers", type=int, default=1, help="scoring processes")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_quarantine.json"))
    args = ap.parse_args(argv)
    command = " ".join(shlex.quote(a) for a in [os.path.relpath(sys.argv[0])] + sys.argv[1:])

    os.makedirs(args.work, exist_ok=True)
    corrupted = os.path.join(args.work, "with_quarantine")
    t0 = time.perf_counter()
    truth = build_corrupted(args.clean, corrupted, seed=args.fault_seed)
    arms = make_arms(corrupted, os.path.join(args.work, "without_quarantine"),
                     workers=args.workers)
    prep_s = time.perf_counter() - t0
    faulty = {e["episode"] for e in truth if e["fault"] is not None}
    q = set(arms.quarantined)

    rows = []
    for (name, label), data in zip(ARMS, (arms.without, arms.with_quarantine), strict=True):
        row = run_arm(name, data, os.path.join(args.work, "runs", name), args)
        row["label"] = label
        rows.append(row)
    a, b = rows
    cmp = compare_rates(a["successes"], a["rollouts"], b["successes"], b["rollouts"],
                        names=("without quarantine", "with quarantine"))
    for row, key in ((a, "a_wilson95"), (b, "b_wilson95")):
        row["success_rate"] = row["successes"] / row["rollouts"] if row["rollouts"] else None
        row["wilson95"] = cmp[key]
    result = {
        "benchmark": "bench_quarantine",
        "command": command,
        "machine": machine(),
        "clean": os.path.abspath(args.clean),
        "task": args.task,
        "config": {k: v for k, v in vars(args).items() if k not in ("out",)},
        "protocol": get_protocol("cpu", epochs=args.epochs, steps_per_epoch=args.steps_per_epoch,
                                 batch_size=args.batch_size).to_dict(),
        "corruption_plan": [{"fault": k, "kwargs": kw} for k, kw in CORRUPTION_PLAN],
        "truth": truth,
        "quarantined": sorted(q),
        "corrupted_quarantined": sorted(q & faulty),
        "corrupted_missed": sorted(faulty - q),
        "clean_quarantined": sorted(q - faulty),
        "scores": {str(k): v for k, v in arms.scores.items()},
        "arms": rows,
        "arms_differ_exactly_in_quarantine": sorted(set(a["episodes"]) - set(b["episodes"]))
        == sorted(q) and set(b["episodes"]) <= set(a["episodes"]),
        "comparison": cmp,
        "timing_s": {"prepare_and_score": prep_s,
                     "total": time.perf_counter() - t0},
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=1, default=str)

    n_clean = len(truth) - len(faulty)
    print(f"quarantine benchmark: task {args.task}, {n_clean} clean + {len(faulty)} corrupted "
          f"episodes; quarantined {len(q)} ({len(q & faulty)}/{len(faulty)} corrupted, "
          f"{len(q - faulty)} clean)")
    print(f"{'arm':<22}{'episodes':>9}{'final loss':>12}{'success':>10}  {'Wilson 95%':<16}"
          f"{'train s':>8}{'eval s':>8}")
    for r in rows:
        lo, hi = r["wilson95"]
        loss = "nan" if r["final_loss"] is None else f"{r['final_loss']:.3f}"
        print(f"{r['arm'] + ' ' + r['label']:<22}"
              f"{len(r['episodes']):>9}{loss:>12}{r['successes']:>5}/{r['rollouts']:<4}"
              f"  [{lo:.2f}, {hi:.2f}]    {r['train_s']:>8.0f}{r['eval_s']:>8.0f}")
        if r["eval_error"]:
            print(f"  arm {r['arm']}: evaluation failed ({r['eval_error']}); counted 0 successes")
    print(f"difference (B - A): {cmp['difference']:+.3f}; {cmp['conclusion']}")
    print(f"command: {command}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
