"""`cslam compare`: a grid of methods x iterations x seeds run with the one-process
driver on every core, summarised as mean and 95% interval per method and iteration
count."""

from __future__ import annotations

import csv
import json
import math
import multiprocessing
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from world.scenario import Scenario

ITERATIVE = ("weight", "posterior")
METHODS = ("single", "no-consensus", "weight", "posterior")

# Figures per cell: name in the table -> how to get it from a run's summary.
FIGURES: dict[str, Callable[[dict], float]] = {}


def robot_mean(key: str) -> Callable[[dict], float]:
    def get(summary: dict) -> float:
        vals = [r[key] for r in summary["robots"].values() if r.get(key) is not None]
        return float(np.mean(vals)) if vals else math.nan
    return get


FIGURES["map_error_m"] = robot_mean("map_error_m")
FIGURES["map_error_aligned_m"] = robot_mean("map_error_aligned_m")
FIGURES["ate_m"] = robot_mean("ate_rmse_m")
FIGURES["coverage"] = robot_mean("coverage")
FIGURES["full_coverage_step"] = robot_mean("full_coverage_step")
FIGURES["robots_full"] = lambda s: float(sum(
    r.get("full_coverage_step") is not None for r in s["robots"].values()))
FIGURES["compute_ms"] = robot_mean("compute_ms_median")
FIGURES["bytes_per_step"] = robot_mean("bytes_per_step")
FAIR_FIGURES = ("ate_aligned_m", "ate_aligned_run_m", "rpe_trans_1s_m", "rpe_rot_1s_deg",
                "rpe_trans_10s_m", "rpe_rot_10s_deg", "spurious", "nees_pose",
                "nees_pose_in95", "nees_landmarks", "nees_landmarks_in95")
"""The frame-fair and consistency figures (robot means of summary.json's), a table of
their own."""
FIGURES.update({name: robot_mean(name) for name in FAIR_FIGURES})


@dataclass(frozen=True, slots=True)
class Cell:
    """One run of the grid."""

    method: str
    iterations: int
    seed: int

    @property
    def name(self) -> str:
        it = f"-{self.iterations}" if self.method in ITERATIVE else ""
        return f"{self.method}{it}/seed{self.seed}"


def grid(methods: Iterable[str], iterations: Iterable[int], seeds: Iterable[int]) -> list[Cell]:
    """The cells to run: iterative methods at every iteration count, the baselines once."""
    iterations = list(iterations)
    cells = []
    for m in methods:
        for it in (iterations if m in ITERATIVE else iterations[:1]):
            cells.extend(Cell(m, it, s) for s in seeds)
    return cells


def _run_cell(scenario: Scenario, cell: Cell, out: Path) -> tuple[Cell, dict]:
    from cslam.sim import simulate

    sc = scenario.with_overrides(method=cell.method, iterations=cell.iterations, seed=cell.seed)
    folder = out / cell.name
    summary_file = folder / "summary.json"
    if summary_file.exists():  # resumable: a finished cell is not run again
        return cell, json.loads(summary_file.read_text())
    return cell, simulate(sc, folder, run_id=cell.name.replace("/", "-"))


def run_grid(scenario: Scenario, cells: list[Cell], out: Path, jobs: int,
             on_done: Callable[[Cell], None] | None = None) -> dict[Cell, dict]:
    """Run every cell (``jobs`` processes, spawned) and return their summaries."""
    results: dict[Cell, dict] = {}
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = [pool.submit(_run_cell, scenario, c, out) for c in cells]
        for fut in as_completed(futures):
            cell, summary = fut.result()
            results[cell] = summary
            if on_done is not None:
                on_done(cell)
    return results


def interval(values: list[float]) -> tuple[float, float, int]:
    """Mean and half-width of the 95% t-interval of the finite values, and their count."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan, 0
    if v.size == 1:
        return float(v[0]), math.nan, 1
    half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
    return float(v.mean()), float(half), int(v.size)


def table(results: dict[Cell, dict]) -> list[dict]:
    """One row per (method, iterations): mean, 95% half-width and n of every figure."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for cell, summary in results.items():
        groups.setdefault((cell.method, cell.iterations), []).append(summary)
    rows = []
    for (method, it), summaries in sorted(
            groups.items(), key=lambda kv: (METHODS.index(kv[0][0]), kv[0][1])):
        row: dict = {"method": method, "iterations": it if method in ITERATIVE else "",
                     "seeds": len(summaries)}
        for name, get in FIGURES.items():
            mean, half, n = interval([get(s) for s in summaries])
            row[name], row[f"{name}_ci95"], row[f"{name}_n"] = mean, half, n
        rows.append(row)
    return rows


def write_table(rows: list[dict], out: Path) -> tuple[Path, Path]:
    """compare.csv (every number) and compare.md (mean ± half-width)."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out / "compare.csv", out / "compare.md"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    paper = [name for name in FIGURES if name not in FAIR_FIGURES]
    md_path.write_text(
        "\n".join(_md_table(rows, paper)) + "\n\nFrame-fair figures (aligned ATE after "
        "the last frame change and over the run, RPE at 1 s and 10 s, spurious "
        "landmarks) and NEES (mean, and fraction in the 95% chi-square band):\n\n"
        + "\n".join(_md_table(rows, FAIR_FIGURES))
        + "\n\nValues: mean ± half-width of the 95% t-interval over seeds; (n) where "
        "fewer seeds had a value.\n")
    return csv_path, md_path


def _md_table(rows: list[dict], names: Iterable[str]) -> list[str]:
    """A markdown table: a line per row of ``table``'s, a column per figure in ``names``."""
    names = list(names)
    head = ["method", "iterations", "seeds", *names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["method"]), str(r["iterations"]), str(r["seeds"])]
        cells += [_fmt(r[n], r[f"{n}_ci95"], r[f"{n}_n"], r["seeds"]) for n in names]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _fmt(mean: float, half: float, n: int, seeds: int) -> str:
    if not math.isfinite(mean):
        return "–"
    digits = 0 if abs(mean) >= 1000 else 2
    text = f"{mean:.{digits}f}"
    if math.isfinite(half):
        text += f" ± {half:.{digits}f}"
    if n < seeds:
        text += f" ({n})"
    return text


def parse_seeds(text: str) -> list[int]:
    """'1-10' or '1,3,5' or a mix like '1-3,7'."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-", 1))
            if hi < lo:
                raise ValueError(f"seed range {part!r} runs backwards")
            seeds.extend(range(lo, hi + 1))
        elif part:
            seeds.append(int(part))
    if not seeds:
        raise ValueError("no seeds given")
    return seeds
