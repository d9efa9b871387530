#!/usr/bin/env python
"""The storage / loader / policy-quality study: a thin driver over knonik_torchrl.study.

Runs the matrix task x seed x mode (resumable: finished cells are skipped), post-hoc
evaluation of the best and latest checkpoints, the ablations (loader latency and
format-vs-loader, cache mode, Zarr v3, resolution), then writes every table
(markdown + CSV under OUT/tables) and figure (OUT/figures).

Examples::

    # this 2-core machine (about an hour for 3 tasks x 2 seeds x 3 modes)
    nice python benchmarks/study.py --scale cpu --modes hdf5,lossless,lossy \\
        --tasks 0-2 --seeds 0,47 --source data/libero_object --out benchmarks/results/study_cpu
    # the reference protocol, on a GPU machine
    python benchmarks/study.py --scale paper --tasks 0-9 --seeds 0,47 \\
        --source data/libero_object --out runs/study_paper
    # tables and figures only, from whatever has finished
    python benchmarks/study.py --stages tables,figures --out benchmarks/results/study_cpu
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def main(argv: list[str] | None = None) -> int:
    from knonik_torchrl.study import MODES, PROTOCOLS, get_protocol, parse_ids
    from knonik_torchrl.study.runner import STAGES

    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", choices=sorted(PROTOCOLS), default="cpu",
                   help="cpu: fits a 2-core machine; paper: the reference protocol (default cpu)")
    p.add_argument("--modes", default="hdf5,lossless,lossy",
                   help=f"comma-separated modes of {sorted(MODES)} (default hdf5,lossless,lossy; "
                   "hdf5-knonik = raw HDF5 frames through the Knonik loader)")
    p.add_argument("--tasks", default="0-9", help="task ids, e.g. 0-9 or 0,3 (default 0-9)")
    p.add_argument("--seeds", default="0,47", help="training seeds (default 0,47)")
    p.add_argument("--source", default="data/libero_object",
                   help="LIBERO HDF5 directory, one file per task (knonik collect-libero)")
    p.add_argument("--out", required=True, help="study directory (tables, runs, ablations)")
    p.add_argument("--work", default=None,
                   help="converted datasets and caches (default OUT/work; not committed)")
    p.add_argument("--stages", default=",".join(STAGES),
                   help=f"comma-separated subset of {','.join(STAGES)} (default all)")
    p.add_argument("--demos", type=int, help="override the scale's demos per task")
    p.add_argument("--epochs", type=int, help="override the scale's epochs")
    p.add_argument("--steps-per-epoch", type=int, help="override the scale's steps per epoch")
    p.add_argument("--rollouts", type=int, help="override the scale's post-hoc rollouts")
    p.add_argument("--max-steps", type=int, help="override the scale's rollout step limit")
    p.add_argument("--eval-workers", type=int, help="override the simulator processes")
    p.add_argument("--convert-workers", type=int, default=1, help="processes for knonik convert")
    p.add_argument("--progress", action="store_true", help="progress bars in train/eval")
    args = p.parse_args(argv)

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        p.error(f"unknown mode(s) {unknown}; expected some of {sorted(MODES)}")
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        p.error(f"unknown stage(s) {bad}; expected some of {list(STAGES)}")
    protocol = get_protocol(args.scale, demos=args.demos, epochs=args.epochs,
                            steps_per_epoch=args.steps_per_epoch,
                            posthoc_rollouts=args.rollouts, max_steps=args.max_steps,
                            eval_workers=args.eval_workers)
    if set(stages) <= {"tables", "figures"}:
        from knonik_torchrl.study import write_study_tables

        print(write_study_tables(args.out))
        if "figures" in stages:
            from knonik_torchrl.study.figures import save_figures

            for f in save_figures(args.out):
                print(f)
        return 0

    from knonik_torchrl.study.runner import StudyConfig, run_study

    cfg = StudyConfig(
        protocol=protocol, modes=modes, tasks=parse_ids(args.tasks), seeds=parse_ids(args.seeds),
        source=args.source, out=args.out, work=args.work, stages=stages,
        command="python benchmarks/study.py " + " ".join(shlex.quote(a) for a in (
            argv if argv is not None else sys.argv[1:])),
        convert_workers=args.convert_workers, progress=args.progress,
    )
    print(run_study(cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
