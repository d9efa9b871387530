"""Human-readable summaries of a training run and an evaluation (what the CLI prints)."""

from __future__ import annotations

from typing import Any

from knonik_torchrl.trainers.evaluate import EvalResult

__all__ = ["format_train_summary", "format_eval_summary", "format_table"]


def _ms(x: float | None) -> str:
    return "-" if x is None or x != x else f"{x * 1000:.1f} ms"


def format_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """A plain-text table of ``rows`` restricted to ``columns``.

    Examples:
        >>> print(format_table([{"a": 1, "b": "x"}], ["a", "b"]))
        a | b
        --+--
        1 | x
    """
    cells = [[str(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = [" | ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)).rstrip()]
    lines.append("-+-".join("-" * w for w in widths))
    lines += [
        " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip() for row in cells
    ]
    return "\n".join(lines)


def format_train_summary(m: dict[str, Any], run_dir: str) -> str:
    """A few lines: loss, throughput, data wait, success."""
    curve = m.get("loss_curve") or []
    first = curve[0]["loss"] if curve else float("nan")
    last = curve[-1]["loss"] if curve else float("nan")
    lines = [
        f"run: {run_dir} ({m['epochs']} epochs, {m['steps']} steps, "
        f"{m['train_time_s']:.1f} s training)",
        f"loss: {first:.3f} -> {last:.3f}",
        f"throughput: {m['throughput_samples_per_s'] or 0:.1f} samples/s, "
        f"{m['steps_per_s'] or 0:.2f} steps/s",
        f"batch fetch: mean {_ms(m['batch_fetch_s']['mean'])}, "
        f"p99 {_ms(m['batch_fetch_s']['p99'])}; inter-step gap: mean "
        f"{_ms(m['inter_step_gap_s']['mean'])}; stalls: {m['stall_count']}",
        f"data wait gap/(step+gap): {100 * m['data_wait_fraction']:.2f}% "
        f"({m['utilisation_label']})",
    ]
    if m.get("ranks"):
        fetch = ", ".join(_ms(r["batch_fetch_s"]["mean"]) for r in m["ranks"])
        wait = ", ".join(f"{100 * r['data_wait_fraction']:.2f}%" for r in m["ranks"])
        lines.append(
            f"ranks: {m['world_size']} ({m['backend']}); batch fetch mean per rank: {fetch}; "
            f"data wait per rank: {wait}"
        )
    if m.get("success_rate") is not None:
        lo, hi = m["success_wilson95"]
        lines.append(
            f"success: {100 * m['success_rate']:.1f}% (95% CI {100 * lo:.1f}-{100 * hi:.1f}%), "
            f"max online {100 * m['max_online_success']:.1f}%"
        )
    lines.append(f"metrics: {run_dir}/metrics.json")
    return "\n".join(lines)


def format_eval_summary(r: EvalResult) -> str:
    lo, hi = r.interval
    lengths = [x.length for x in r.rollouts]
    mean_len = sum(lengths) / len(lengths) if lengths else 0.0
    return (
        f"task {r.task_id}: {r.successes}/{r.n} successes = {100 * r.success_rate:.1f}% "
        f"(Wilson 95% {100 * lo:.1f}-{100 * hi:.1f}%), mean length {mean_len:.0f} steps, "
        f"{r.wall_time_s:.0f} s with {r.workers} worker(s)"
    )
