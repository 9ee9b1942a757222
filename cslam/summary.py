"""A terminal table of a run's summary (the dict ``Recorder.close`` returns)."""

from __future__ import annotations

from typing import Any

from rich.table import Table

_UNITS = ("B", "kB", "MB", "GB", "TB")


def human_bytes(n: float | None) -> str:
    """A byte count in decimal units: ``512 B``, ``1.5 kB``, ``2.3 MB``; ``-`` for None."""
    if n is None:
        return "-"
    value, exp = float(n), 0
    while abs(value) >= 1000.0 and exp < len(_UNITS) - 1:
        value /= 1000.0
        exp += 1
    return f"{int(value)} B" if exp == 0 else f"{value:.1f} {_UNITS[exp]}"


def _num(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def summary_table(summary: dict[str, Any]) -> Table:
    """One row per robot (map error, map RMSE, ATE, aligned ATE since the last frame
    change, coverage, full-coverage step, compute and wait medians, bytes sent and
    received), then a totals row."""
    title = (f"{summary.get('method')}  iterations {summary.get('iterations')}  "
             f"seed {summary.get('seed')}")
    if summary["totals"].get("wall_s") is not None:
        title += f"  wall {summary['totals']['wall_s']:.1f} s"
    table = Table(title=title)
    table.add_column("robot")
    for name in ("map err (m)", "map RMSE (m)", "ATE (m)", "aligned ATE (m)", "coverage",
                 "full at step",
                 "compute ms", "wait ms", "sent", "recv"):
        table.add_column(name, justify="right")
    for k, r in summary["robots"].items():
        table.add_row(
            k, _num(r["map_error_m"], ".3f"), _num(r["map_rmse_m"], ".3f"),
            _num(r["ate_rmse_m"], ".3f"), _num(r["ate_aligned_m"], ".3f"),
            _num(r["coverage"], "d"),
            _num(r["full_coverage_step"], "d"), _num(r["compute_ms_median"], ".1f"),
            _num(r["wait_ms_median"], ".1f"), human_bytes(r["bytes_sent"]),
            human_bytes(r["bytes_recv"]))
    t = summary["totals"]
    table.add_section()
    table.add_row(
        "mean / total", _num(t["map_error_m"], ".3f"), _num(t["map_rmse_m"], ".3f"),
        _num(t["ate_rmse_m"], ".3f"), _num(t["ate_aligned_m"], ".3f"),
        _num(t["coverage"], ".1f"), "", "", "",
        human_bytes(t["bytes_sent"]), human_bytes(t["bytes_recv"]), style="bold")
    return table
