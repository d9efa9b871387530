"""Training reads from an object store: local disk against a loopback S3 API.

One LIBERO-Object dataset (``--episodes`` demos converted ``--preset lossless`` from
``--source``, or the first ``--episodes`` episodes of ``--dataset``: the run prints how
many it holds and how many it used) is read through ``KnonikStorage`` + the window
sampler (``TensorDictReplayBuffer``, batches of ``--batch-size`` x ``--seq-len``) in
each read arm:

* ``local``: the dataset directory on the local disk;
* ``s3-0ms`` / ``s3-50ms``: the same files in a bucket of moto's S3 server on
  ``127.0.0.1`` (run in a child process, so its Python work does not share this
  process's GIL), each request delayed by 0 / 50 ms (``--latency-ms``).

Each read arm starts with an empty decoded cache (``--cache``, a fresh directory) and
measures: time to first batch (opening the dataset included), the cold pass (one epoch
of windows, every episode decoded once), warm batch fetch (``--batches`` batches once
every episode is resident: median, p90), and the bytes and requests the dataset's
storage served (the S3 server's counters; for the local disk, reads through
``LocalFileSystem``). The bars of issue 14: warm batch fetch over S3 with 50 ms latency
within 1.2x of local disk, and time to first batch <= 2 s.

The ``train-capped`` arm trains with the decoded cache's disk budget far below the
data: ``knonik train`` (``cpu-small``, ``--train-steps`` steps, task ``--train-task``
of the whole dataset, from the S3 bucket or the local directory: ``--train-data``) in a
child process with ``--cache mmap --max-active-episodes K --cache-limit L``, where L is
``--limit-fraction`` (default 1/10) of the decoded bytes of the task's episodes over the
keys the policy reads (``KnonikStorage.episode_nbytes``, the storage's own estimate). Every
``POLL_S`` s it reads the trainer's process-tree RSS and the bytes of every file in its
fresh cache directory (``KNONIK_CACHE_DIR``); it reports their peaks, the trainer's own
peak RSS (``VmHWM``), the steps and the wall time. Its bar: the directory's peak is at
most L plus one (the largest) decoded episode. Evicted episodes the trainer still maps
hold disk blocks outside the directory until unmapped (at most K episodes): not counted.

Each arm is a function ``arm(ctx) -> row`` that :func:`arms_for` lists by name;
``--arms`` picks some of them (default: all).

    nice -n 19 .venv/bin/python benchmarks/bench_remote.py                  # the full run
    nice -n 19 .venv/bin/python benchmarks/bench_remote.py --episodes 3 --batches 5 \
        --train-steps 5                                                      # tiny

Prints tables and writes JSON (machine description, exact command) to
``benchmarks/results/bench_remote.json`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # tests/s3_fixtures.py: the loopback S3 server

from s3_fixtures import LoopbackS3, loopback_environment, restore_environment  # noqa: E402

from knonik_torchrl.format.io import LocalFileSystem  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "bench_remote.json"
SOURCE = ROOT / "data" / "libero_object"
POLL_S = 0.1  # train-capped: seconds between two readings of RSS and cache directory
ENTRY_SLACK = 4096  # bytes per key an entry file holds besides its array (header: ~300)


@dataclass
class Context:
    """What every arm gets: the local dataset, the S3 server and bucket, the options."""

    args: argparse.Namespace
    local: Path
    work: Path
    server: LoopbackS3 | None = None
    url: str | None = None
    episodes: list[int] | None = None  # the read arms' episodes (first --episodes)
    rows: list[dict[str, Any]] = field(default_factory=list)


# -- the dataset ------------------------------------------------------------------------
def prepare_dataset(args: argparse.Namespace, work: Path) -> Path:
    """``--dataset``, or the first ``--episodes`` demos of ``--source`` converted."""
    if args.dataset:
        return Path(args.dataset)
    from knonik_torchrl.envs import hdf5
    from knonik_torchrl.envs.convert import convert

    subset = work / "source"
    left = args.episodes
    for file in hdf5.iter_hdf5_files(args.source):  # file order, then demo order
        if left <= 0:
            break
        names = hdf5.list_demos(file)[:left]
        demos = {d: (hdf5.read_demo(file, d), hdf5.read_demo_attrs(file, d)) for d in names}
        hdf5.write_demos(subset / file.name, demos, file_attrs=hdf5.read_file_attrs(file))
        left -= len(names)
    dst = work / "dataset"
    t = time.perf_counter()
    convert(subset, dst, preset=args.preset, workers=args.workers, progress=False)
    print(f"converted {args.episodes} episodes ({args.preset}) in {time.perf_counter() - t:.1f} s")
    return dst


def episode_subset(args: argparse.Namespace, local: Path) -> tuple[list[int], int]:
    """The first ``--episodes`` episodes of the dataset, and how many it holds (printed)."""
    from knonik_torchrl.format import Dataset

    held = len(Dataset(local))
    used = list(range(min(held, args.episodes)))
    note = "" if held == args.episodes else f" (--episodes {args.episodes})"
    print(f"dataset {local}: {held} episodes; the read arms use the first {len(used)}{note}; "
          f"train-capped trains task {args.train_task} of all {held}")
    return used, held


def upload(local: Path, server: LoopbackS3) -> str:
    """Copy the dataset's files into a new bucket, one PUT each; returns its URL."""
    from knonik_torchrl.format.remote import FsspecFileSystem

    url = f"s3://{server.make_bucket()}/dataset"
    fs = FsspecFileSystem("s3", server.storage_options())
    for file in sorted(p for p in local.rglob("*") if p.is_file()):
        rel = file.relative_to(local).as_posix()
        if not rel.startswith("."):  # the lock file and stray temporaries stay behind
            fs.write_atomic(f"{url}/{rel}", file.read_bytes())
    return url


# -- counting reads of the local disk ----------------------------------------------------
@contextmanager
def counting_local_reads() -> Iterator[dict[str, int]]:
    """Count requests and bytes of ``LocalFileSystem`` reads while the block runs."""
    counts = {"requests": 0, "bytes": 0}
    read_bytes, read_ranges = LocalFileSystem.read_bytes, LocalFileSystem.read_ranges

    def counted_bytes(fs: LocalFileSystem, path: str, offset: int = 0,
                      length: int | None = None) -> bytes:
        data = read_bytes(fs, path, offset, length)
        counts["requests"] += 1
        counts["bytes"] += len(data)
        return data

    def counted_ranges(fs: LocalFileSystem, ranges: Any) -> list[bytes]:
        return [counted_bytes(fs, *r) for r in ranges]

    LocalFileSystem.read_bytes = counted_bytes  # type: ignore[method-assign,assignment]
    LocalFileSystem.read_ranges = counted_ranges  # type: ignore[method-assign,assignment]
    try:
        yield counts
    finally:
        LocalFileSystem.read_bytes = read_bytes  # type: ignore[method-assign]
        LocalFileSystem.read_ranges = read_ranges  # type: ignore[method-assign]


# -- one measurement ---------------------------------------------------------------------
def measure(path: str, storage_options: dict[str, Any] | None, ctx: Context) -> dict[str, Any]:
    """Time to first batch, cold pass and warm batch fetch of one fresh storage."""
    from torchrl.data import TensorDictReplayBuffer

    from knonik_torchrl.loaders.keys import DEFAULT_OBS_KEYS, stored_keys
    from knonik_torchrl.samplers import KnonikWindowSampler
    from knonik_torchrl.storages import KnonikStorage

    args = ctx.args
    cache_dir = Path(tempfile.mkdtemp(prefix="cache-", dir=ctx.work))
    t0 = time.perf_counter()
    storage = KnonikStorage(path, storage_options=storage_options, cache=args.cache,
                            cache_dir=cache_dir, keys=stored_keys(DEFAULT_OBS_KEYS),
                            episodes=ctx.episodes)
    sampler = KnonikWindowSampler(args.seq_len, seed=0, without_replacement=True)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=args.batch_size)
    rb.sample()
    first = time.perf_counter() - t0
    epoch = max(1, sampler.sampleable_count(storage) // args.batch_size)
    for _ in range(epoch - 1):
        rb.sample()
    cold = time.perf_counter() - t0
    storage.cache.wait()
    warm = []
    for _ in range(args.batches):
        t = time.perf_counter()
        rb.sample()
        warm.append(time.perf_counter() - t)
    episodes = len(storage.episode_lengths)
    decodes = storage.cache.decodes
    storage.close()
    shutil.rmtree(cache_dir, ignore_errors=True)
    warm.sort()
    return {
        "episodes": episodes,
        "decodes": decodes,
        "first_batch_s": first,
        "cold_pass_s": cold,
        "cold_batches": epoch,
        "warm_batch_median_s": statistics.median(warm),
        "warm_batch_p90_s": warm[min(len(warm) - 1, int(0.9 * len(warm)))],
        "warm_batches": len(warm),
    }


# -- the arms: name -> arm(ctx) -> row -----------------------------------------------------
def arm_local(ctx: Context) -> dict[str, Any]:
    with counting_local_reads() as counts:
        row = measure(str(ctx.local), None, ctx)
    return {"arm": "local", "latency_ms": 0.0, **row, "requests": counts["requests"],
            "bytes_fetched": counts["bytes"]}


def s3_arm(latency_ms: float) -> Callable[[Context], dict[str, Any]]:
    """The arm reading the dataset from the loopback S3 server at ``latency_ms``."""

    def arm(ctx: Context) -> dict[str, Any]:
        if ctx.server is None or ctx.url is None:
            raise RuntimeError("the S3 arms need the server started and the dataset uploaded")
        ctx.server.latency_s = latency_ms / 1000.0
        ctx.server.reset_counters()
        try:
            row = measure(ctx.url, ctx.server.storage_options(), ctx)
        finally:
            ctx.server.latency_s = 0.0
        return {"arm": f"s3-{latency_ms:g}ms", "latency_ms": latency_ms, **row,
                "requests": ctx.server.requests, "bytes_fetched": ctx.server.bytes_sent}

    return arm


# -- the train-capped arm: training with a disk budget far below the decoded data ---------
def trained_episode_bytes(data: str, options: dict[str, Any] | None,
                          task: int) -> tuple[list[int], int]:
    """Decoded bytes of each episode ``knonik train --task task`` reads, and its key count.

    The trainer's own view (:func:`~knonik_torchrl.trainers.data.open_training_data`:
    the task's episodes, the ``cpu-small`` policy's keys, float32), sized by
    ``KnonikStorage.episode_nbytes`` from lengths and schema; nothing is decoded.
    """
    from knonik_torchrl.policies import get_policy_config
    from knonik_torchrl.trainers.data import open_training_data, policy_keys

    keys = policy_keys(get_policy_config("cpu-small"))
    view = open_training_data("knonik", data, task=task, batch_size=1, seq_len=1, seed=0,
                              obs_keys=keys, storage_options=options)
    try:
        storage = view.loader.storage  # type: ignore[attr-defined]
        return [storage.episode_nbytes(int(i)) for i in storage.episode_ids], len(storage.keys)
    finally:
        view.close()


def dir_bytes(root: Path) -> int:
    """Apparent size of every file under ``root`` (files vanishing meanwhile skipped)."""
    total = 0
    for folder, _, files in os.walk(root):
        for name in files:
            try:
                total += os.lstat(os.path.join(folder, name)).st_size
            except FileNotFoundError:
                pass
    return total


def watch(cmd: list[str], env: dict[str, str], cache_dir: Path,
          log: Path) -> tuple[float, dict[str, int]]:
    """Run ``cmd`` to its end, reading its tree's RSS and ``cache_dir``'s bytes every
    ``POLL_S`` s; returns the wall time and the peaks. A failed run raises with its log."""
    from knonik_torchrl.metrics.hardware import process_tree_rss

    peaks = {"rss": 0, "disk": 0, "polls": 0}
    t0 = time.perf_counter()
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
        while proc.poll() is None:
            peaks["rss"] = max(peaks["rss"], process_tree_rss(proc.pid))
            peaks["disk"] = max(peaks["disk"], dir_bytes(cache_dir))
            peaks["polls"] += 1
            time.sleep(POLL_S)
    wall = time.perf_counter() - t0
    peaks["disk"] = max(peaks["disk"], dir_bytes(cache_dir))
    if proc.returncode != 0:
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"knonik train exited with {proc.returncode}; {log} ends:\n{tail}")
    return wall, peaks


def train_command(ctx: Context, data: str, limit: int, run_dir: Path) -> list[str]:
    """``knonik train`` on ``data`` with the capped, disk-budgeted mmap cache."""
    args = ctx.args
    cmd = [str(Path(sys.executable).with_name("knonik")), "train", "--data", data,
           "--task", str(args.train_task), "--config", "cpu-small", "--cache", "mmap",
           "--max-active-episodes", str(args.max_active_episodes), "--cache-limit", str(limit),
           "--epochs", "1", "--steps-per-epoch", str(args.train_steps),
           "--batch-size", str(args.batch_size), "--seq-len", str(args.seq_len),
           "--eval-every", "0", "--device", "cpu", "--out", str(run_dir), "--no-progress"]
    if data.startswith("s3://") and ctx.server is not None:
        options = ctx.work / "storage_options.json"  # @FILE: keeps the secret off argv
        options.write_text(json.dumps(ctx.server.storage_options()))
        cmd += ["--storage-options", f"@{options}"]
    return cmd


def arm_train_capped(ctx: Context) -> dict[str, Any]:
    args = ctx.args
    remote = args.train_data == "s3"
    if remote and (ctx.server is None or ctx.url is None):
        raise RuntimeError("--train-data s3 needs the server started and the dataset uploaded")
    data = ctx.url if remote and ctx.url else str(ctx.local)
    options = ctx.server.storage_options() if remote and ctx.server else None
    sizes, nkeys = trained_episode_bytes(data, options, args.train_task)
    decoded = sum(sizes)
    limit = max(1, int(decoded * args.limit_fraction))
    one_episode = max(sizes) + ENTRY_SLACK * nkeys
    cache_dir, run_dir = ctx.work / "train-cache", ctx.work / "train-run"
    cache_dir.mkdir()
    print(f"  task {args.train_task}: {len(sizes)} episodes, {decoded / 1e6:.1f} MB decoded; "
          f"cache_limit {limit / 1e6:.1f} MB, max_active_episodes {args.max_active_episodes}",
          flush=True)
    env = {**os.environ, "KNONIK_CACHE_DIR": str(cache_dir)}
    if remote and ctx.server is not None:
        ctx.server.reset_counters()
    cmd = train_command(ctx, data, limit, run_dir)
    wall, peaks = watch(cmd, env, cache_dir, ctx.work / "train.log")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    return {
        "arm": "train-capped", "data": "s3-0ms" if remote else "local",
        "task": args.train_task, "episodes": len(sizes), "steps": metrics["steps"],
        "max_active_episodes": args.max_active_episodes,
        "decoded_total_bytes": decoded, "cache_limit_bytes": limit,
        "decoded_over_limit": decoded / limit, "episode_bytes_max": one_episode,
        "disk_peak_bytes": peaks["disk"], "disk_peak_over_limit": peaks["disk"] / limit,
        "rss_peak_tree_bytes": peaks["rss"], "trainer_peak_rss_bytes": metrics["peak_rss_bytes"],
        "polls": peaks["polls"], "poll_s": POLL_S, "wall_s": wall,
        "train_time_s": metrics["train_time_s"], "steps_per_s": metrics["steps_per_s"],
        "requests": ctx.server.requests if remote and ctx.server else None,
        "bytes_fetched": ctx.server.bytes_sent if remote and ctx.server else None,
    }


def arms_for(args: argparse.Namespace) -> dict[str, Callable[[Context], dict[str, Any]]]:
    """Every arm, in order: local disk, one S3 arm per ``--latency-ms``, train-capped."""
    arms: dict[str, Callable[[Context], dict[str, Any]]] = {"local": arm_local}
    for ms in args.latency_ms:
        arms[f"s3-{ms:g}ms"] = s3_arm(ms)
    arms["train-capped"] = arm_train_capped
    return arms


def needs_server(args: argparse.Namespace, names: list[str]) -> bool:
    return any(n.startswith("s3-") for n in names) or (
        "train-capped" in names and args.train_data == "s3")


# -- report ---------------------------------------------------------------------------------
def bars(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Issue 14's bars, from the rows of one run."""
    by = {r["arm"]: r for r in rows}
    out: dict[str, Any] = {}
    local = by.get("local")
    s3 = by.get("s3-50ms")
    if local and s3:
        ratio = s3["warm_batch_median_s"] / local["warm_batch_median_s"]
        out["warm_s3_50ms_over_local"] = ratio
        out["warm_within_1.2x"] = ratio <= 1.2
    out["first_batch_le_2s"] = {r["arm"]: r["first_batch_s"] <= 2.0
                                for r in rows if "first_batch_s" in r}
    train = by.get("train-capped")
    if train:
        limit = train["cache_limit_bytes"]
        out["decoded_ge_10x_limit"] = train["decoded_total_bytes"] >= 10 * limit
        out["disk_peak_le_limit_plus_one_episode"] = (
            train["disk_peak_bytes"] <= limit + train["episode_bytes_max"])
    return out


def aligned(lines: Sequence[Sequence[str]]) -> str:
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True))
                     for line in lines)


def read_table(rows: list[dict[str, Any]]) -> str:
    lines = [("arm", "episodes", "first batch", "cold pass", "warm median", "warm p90",
              "requests", "MB fetched")]
    lines += [(r["arm"], str(r["episodes"]), f"{r['first_batch_s']:.2f} s",
               f"{r['cold_pass_s']:.1f} s / {r['cold_batches']} b",
               f"{1e3 * r['warm_batch_median_s']:.1f} ms",
               f"{1e3 * r['warm_batch_p90_s']:.1f} ms",
               str(r["requests"]), f"{r['bytes_fetched'] / 1e6:.1f}") for r in rows]
    return aligned(lines)


def train_table(rows: list[dict[str, Any]]) -> str:
    def mb(n: int) -> str:
        return f"{n / 1e6:.1f} MB"

    lines = [("arm", "data", "episodes", "decoded", "cache_limit", "disk peak", "peak/limit",
              "RSS peak: tree / trainer", "steps", "wall")]
    lines += [(r["arm"], r["data"], str(r["episodes"]), mb(r["decoded_total_bytes"]),
               mb(r["cache_limit_bytes"]), mb(r["disk_peak_bytes"]),
               f"{r['disk_peak_over_limit']:.2f}",
               f"{mb(r['rss_peak_tree_bytes'])} / {mb(r['trainer_peak_rss_bytes'])}",
               str(r["steps"]), f"{r['wall_s']:.0f} s") for r in rows]
    return aligned(lines)


def table(rows: list[dict[str, Any]]) -> str:
    """The read arms' table, then the train-capped arm's."""
    read = [r for r in rows if "first_batch_s" in r]
    train = [r for r in rows if r["arm"] == "train-capped"]
    return "\n\n".join([*([read_table(read)] if read else []),
                        *([train_table(train)] if train else [])])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=50,
                   help="demos converted, or the first episodes of --dataset read (default 50)")
    p.add_argument("--source", default=str(SOURCE), help="LIBERO HDF5 folder to convert")
    p.add_argument("--dataset", default=None, help="a converted dataset instead (local dir)")
    p.add_argument("--preset", default="lossless", help="preset of the conversion")
    p.add_argument("--workers", type=int, default=1, help="conversion processes")
    p.add_argument("--batches", type=int, default=50, help="warm batches timed (default 50)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seq-len", type=int, default=10)
    p.add_argument("--cache", default="mmap", choices=["mmap", "ram"], help="decoded cache")
    p.add_argument("--latency-ms", type=float, nargs="+", default=[0.0, 50.0],
                   help="per-request latency of each S3 arm (default 0 50)")
    p.add_argument("--arms", default=None,
                   help="comma-separated arms to run (default all: local,s3-0ms,s3-50ms,"
                        "train-capped; the S3 names follow --latency-ms)")
    p.add_argument("--train-data", default="s3", choices=["s3", "local"],
                   help="train-capped reads the bucket (0 ms latency) or the local directory")
    p.add_argument("--train-task", type=int, default=0, help="train-capped: the task trained")
    p.add_argument("--train-steps", type=int, default=300, help="train-capped: steps trained")
    p.add_argument("--max-active-episodes", type=int, default=4,
                   help="train-capped: decoded episodes resident in the trainer (default 4)")
    p.add_argument("--limit-fraction", type=float, default=0.1,
                   help="train-capped: cache_limit over the task's decoded bytes (default 0.1)")
    p.add_argument("--work-dir", default=None, help="scratch folder (default: a temp dir)")
    p.add_argument("--out", default=str(RESULTS), help="JSON output")
    args = p.parse_args(argv)
    known = list(arms_for(args))
    args.arms = known if args.arms is None else [a.strip() for a in args.arms.split(",")]
    unknown = [a for a in args.arms if a not in known]
    if unknown:
        p.error(f"--arms {','.join(unknown)}: unknown arm(s); expected some of {','.join(known)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from knonik_torchrl.machine import describe_machine

    if args.work_dir is not None:
        Path(args.work_dir).mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench_remote-", dir=args.work_dir))
    old_env = loopback_environment()
    server = LoopbackS3().start(process=True) if needs_server(args, args.arms) else None
    arms = arms_for(args)
    try:
        local = prepare_dataset(args, work)
        ctx = Context(args, local, work, server)
        ctx.episodes, held = episode_subset(args, local)
        if server is not None:
            ctx.url = upload(ctx.local, server)
        for name in args.arms:
            print(f"arm {name} ...", flush=True)
            ctx.rows.append(arms[name](ctx))
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(work, ignore_errors=True)
        restore_environment(old_env)
    print(table(ctx.rows))
    result = {
        "benchmark": "bench_remote",
        "command": " ".join([sys.executable, *sys.argv]),
        "machine": describe_machine(device="cpu"),
        "settings": {k: v for k, v in vars(args).items() if k not in ("out", "work_dir")},
        "dataset": {"path": str(local), "episodes_held": held, "episodes_read": len(ctx.episodes)},
        "rows": ctx.rows,
        "bars": bars(ctx.rows),
    }
    print(json.dumps(result["bars"], indent=1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
