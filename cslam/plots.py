"""Figures of results folders and of method comparisons.

The ``plot_*`` and ``shade_*`` functions draw on a matplotlib ``Axes`` they are given
(as evo's plot functions do) and know nothing about files. ``new_figure`` makes an
Agg-backed ``Figure`` without pyplot, so nothing is shared between figures, and
``write_run_figures`` / ``write_compare_figures`` assemble and save the report's PNGs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import EngFormatter, MaxNLocator
from matplotlib.transforms import blended_transform_factory

if TYPE_CHECKING:
    from cslam.results import Period, Run

DPI = 110
PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink",
           "tab:olive", "tab:cyan", "tab:gray", "tab:red")
METHOD_COLORS = {"single": "tab:gray", "no-consensus": "tab:brown", "weight": "tab:blue",
                 "posterior": "tab:green"}
DROP_COLOR = "tab:red"


@dataclass(frozen=True, slots=True)
class Line:
    """One line of a plot: ``y`` over ``x``."""

    label: str
    x: np.ndarray
    y: np.ndarray
    color: str | None = None
    style: str = "-"


@dataclass(frozen=True, slots=True)
class Quantity:
    """A metrics.csv column as a figure shows it."""

    column: str
    name: str  # "compute", "sent"; "" when the figure shows one quantity
    style: str


@dataclass(frozen=True, slots=True)
class FigureSpec:
    """One figure of the report: its file stem, title, quantities and y unit."""

    stem: str
    title: str
    quantities: tuple[Quantity, ...]
    ylabel: str
    unit: str | None = None  # engineering-notation unit of the y axis (bytes)
    landmark_level: bool = False  # a reference line at the number of true landmarks


RUN_FIGURES = (
    FigureSpec("map_error", "Map error (40): mean error of the matched landmarks",
               (Quantity("map_error", "", "-"),), "map error (m)"),
    FigureSpec("coverage", "Mapping coverage: landmarks mapped",
               (Quantity("coverage", "", "-"),), "landmarks", landmark_level=True),
    FigureSpec("pose_error", "Localisation error (41) of the best particle",
               (Quantity("pose_error", "", "-"),), "position error (m)"),
    FigureSpec("processing_time", "Processing time per timestep",
               (Quantity("compute_ms", "compute", "-"), Quantity("wait_ms", "wait", "--")),
               "ms"),
    FigureSpec("communication", "Communication load per timestep",
               (Quantity("bytes_sent", "sent", "-"), Quantity("bytes_recv", "received", "--")),
               "bytes", unit="B"),
)

COMPARE_LABELS = {
    "map_error_m": "map error (m)",
    "map_error_aligned_m": "map error after rigid alignment (m)",
    "ate_m": "ATE, position RMSE (m)",
    "coverage": "landmarks mapped at the end",
    "full_coverage_step": "timestep of full coverage",
    "robots_full": "robots with full coverage",
    "compute_ms": "compute per timestep, median (ms)",
    "bytes_per_step": "bytes per timestep per robot",
    "ate_aligned_m": "ATE after the best SE(2) fit, since the last frame change (m)",
    "ate_aligned_run_m": "ATE after the best SE(2) fit, whole run (m)",
    "rpe_trans_1s_m": "RPE over 1 s, translation (m)",
    "rpe_rot_1s_deg": "RPE over 1 s, rotation (°)",
    "rpe_trans_10s_m": "RPE over 10 s, translation (m)",
    "rpe_rot_10s_deg": "RPE over 10 s, rotation (°)",
    "spurious": "spurious landmarks in the final map",
    "nees_pose": "pose NEES, mean over timesteps (3 dof)",
    "nees_pose_in95": "pose NEES in its 95% band, fraction of timesteps",
    "nees_landmarks": "landmark NEES of the final map, mean (2 dof)",
    "nees_landmarks_in95": "landmark NEES in its 95% band, fraction",
}
COMPARE_UNITS = {"bytes_per_step": "B"}


# ---------------------------------------------------------------------- figure helpers

def new_figure(nrows: int = 1, ncols: int = 1, *, width: float = 8.0,
               row_height: float = 3.0, sharey: bool = False) -> tuple[Figure, np.ndarray]:
    """An Agg-backed figure (no pyplot) with an ``nrows`` x ``ncols`` array of axes
    sharing the x axis."""
    fig = Figure(figsize=(width, 0.6 + row_height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=sharey, squeeze=False)
    return fig, axes


def save(fig: Figure, path: Path) -> Path:
    """Write the figure as a PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    return path


def color_of(i: int) -> str:
    """The i-th colour of the palette (robots of a run, runs of an overlay)."""
    return PALETTE[i % len(PALETTE)]


# ---------------------------------------------------------------------- axes functions

def plot_lines(ax: Axes, lines: Sequence[Line], *, ylabel: str, title: str | None = None,
               xlabel: str = "timestep", unit: str | None = None) -> None:
    """Draw each line; ``unit`` puts the y ticks in engineering notation (``1.5 MB``)."""
    for line in lines:
        ax.plot(line.x, line.y, line.style, color=line.color, label=line.label, lw=1.2)
    if unit is not None:
        ax.yaxis.set_major_formatter(EngFormatter(unit=unit))
    ax.set_ylabel(ylabel)
    ax.set_xlabel(xlabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)


def shade_drops(ax: Axes, periods: Sequence[Period], *, color: str = DROP_COLOR,
                alpha: float = 0.15, label: str | None = "link drop",
                annotate: bool = True) -> None:
    """Shade each link-drop period (timesteps ``start`` to ``end``); ``annotate`` writes
    which link (``1–2``) or robot (``3 isolated``) at the top of each band."""
    top = blended_transform_factory(ax.transData, ax.transAxes)
    for i, p in enumerate(periods):
        ax.axvspan(p.start - 0.5, p.end - 0.5, color=color, alpha=alpha, lw=0,
                   label=label if i == 0 else None)
        if annotate:
            ax.text(p.start, 0.98, f" {p.label}", transform=top, va="top", ha="left",
                    fontsize=7, color=color)


def mark_level(ax: Axes, y: float, label: str) -> None:
    """A dotted horizontal reference line (e.g. the number of true landmarks)."""
    ax.axhline(y, color="0.35", ls=":", lw=1.0, label=label)


def _spans(timestep: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """(start, width) of the runs of consecutive timesteps where ``on`` is true."""
    spans: list[tuple[float, float]] = []
    start = None
    for i, t in enumerate(timestep):
        if on[i] and start is None:
            start = t
        gap = i + 1 == len(timestep) or timestep[i + 1] != t + 1 or not on[i + 1]
        if start is not None and gap:
            spans.append((start - 0.5, t - start + 1.0))
            start = None
    return spans


def plot_modes(ax: Axes, rows: Mapping[str, tuple[np.ndarray, np.ndarray]],
               colors: Sequence[str], *, title: str | None = None) -> None:
    """One row per robot (``rows``: name -> (timesteps, multi flags)) with a bar over
    the timesteps it spent in multi-robot mode."""
    names = list(rows)
    for i, name in enumerate(names):
        t, multi = rows[name]
        ax.broken_barh(_spans(t, multi), (i - 0.35, 0.7), color=colors[i], lw=0)
    ax.set_yticks(range(len(names)), names)
    ax.set_ylim(len(names) - 0.5, -0.5)
    ax.set_xlabel("timestep")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)


def _is_baseline(row: Mapping[str, Any]) -> bool:
    return row.get("iterations") in ("", None)


def _finite(x: object) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def _half(row: Mapping[str, Any], name: str) -> float:
    """The 95% half-width of ``name`` in a comparison row (0 when unknown, n < 2)."""
    half = row.get(f"{name}_ci95")
    return float(half) if _finite(half) else 0.0


def plot_compare(ax: Axes, rows: Sequence[Mapping[str, Any]], name: str) -> bool:
    """Figure ``name`` across methods: the iterating methods as lines over their
    iteration count with 95% error bars, the baselines as horizontal lines with their
    95% band. Returns False (drawing nothing) if no row has a value."""
    have = [r for r in rows if _finite(r.get(name))]
    if not have:
        return False
    methods = list(dict.fromkeys(r["method"] for r in have))
    for i, method in enumerate(methods):
        color = METHOD_COLORS.get(method, color_of(i))
        mine = [r for r in have if r["method"] == method]
        for r in (r for r in mine if _is_baseline(r)):
            mean, half = float(r[name]), _half(r, name)
            ax.axhline(mean, color=color, ls="--", lw=1.2, label=f"{method} (baseline)")
            if half > 0:
                ax.axhspan(mean - half, mean + half, color=color, alpha=0.12, lw=0)
        steps = sorted((r for r in mine if not _is_baseline(r)), key=lambda r: r["iterations"])
        if steps:
            ax.errorbar([r["iterations"] for r in steps], [r[name] for r in steps],
                        yerr=[_half(r, name) for r in steps], color=color, marker="o",
                        capsize=3, lw=1.2, label=method)
    iterations = sorted({r["iterations"] for r in rows if not _is_baseline(r)})
    if iterations:
        ax.set_xticks(iterations)
        ax.set_xlabel("consensus iterations (λ)")
    else:
        ax.set_xticks([])
    ax.set_ylabel(COMPARE_LABELS.get(name, name))
    if name in COMPARE_UNITS:
        ax.yaxis.set_major_formatter(EngFormatter(unit=COMPARE_UNITS[name]))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return True


# ---------------------------------------------------------------------- report figures

def _run_figure(run: Run, spec: FigureSpec) -> Figure:
    """One run: one axes per quantity, one line per robot, drops shaded."""
    fig, axes = new_figure(len(spec.quantities), 1)
    fig.suptitle(f"{spec.title} — {run.label}", fontsize=11)
    for ax, q in zip(axes[:, 0], spec.quantities, strict=True):
        lines = [Line(f"robot {k}", s.timestep, s.values[q.column], color_of(i))
                 for i, (k, s) in enumerate(run.robots.items())]
        plot_lines(ax, lines, ylabel=f"{q.name} ({spec.ylabel})" if q.name else spec.ylabel,
                   unit=spec.unit)
        shade_drops(ax, run.drops)
        if spec.landmark_level and run.landmarks:
            mark_level(ax, run.landmarks, f"{run.landmarks} landmarks")
        ax.legend(fontsize=8, ncols=2)
    for ax in axes[:-1, 0]:
        ax.set_xlabel("")
    return fig


def _grid(n: int) -> tuple[int, int]:
    cols = 1 if n == 1 else 2
    return math.ceil(n / cols), cols


def _overlay_figure(runs: Sequence[Run], spec: FigureSpec) -> Figure:
    """Several runs: one axes per robot, one line per run (and quantity); the drops
    that cut a link of the robot, in any of the runs, shaded."""
    robots = sorted({k for run in runs for k in run.robots})
    nrows, ncols = _grid(len(robots))
    fig, axes = new_figure(nrows, ncols, width=10.0 if ncols > 1 else 8.0,
                           row_height=2.6, sharey=True)
    fig.suptitle(spec.title, fontsize=11)
    for ax, k in zip(axes.flat, robots, strict=False):
        lines = []
        for i, run in enumerate(runs):
            if k not in run.robots:
                continue
            s = run.robots[k]
            lines += [Line(f"{run.label} {q.name}".rstrip(), s.timestep, s.values[q.column],
                           color_of(i), q.style) for q in spec.quantities]
        drops = {p for run in runs for p in run.drops if p.involves(k)}
        shade_drops(ax, sorted(drops, key=lambda p: (p.start, p.robots)), label=None)
        plot_lines(ax, lines, ylabel=spec.ylabel, title=f"robot {k}", unit=spec.unit)
        if spec.landmark_level and runs[0].landmarks:
            mark_level(ax, runs[0].landmarks, f"{runs[0].landmarks} landmarks")
    for ax in axes.flat[len(robots):]:
        ax.set_visible(False)
    for ax in axes[:-1].flat:
        ax.set_xlabel("")
    legend = {}  # label -> handle, over every panel (a run may lack a robot)
    for ax in axes.flat[:len(robots)]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    handles, labels = list(legend.values()), list(legend)
    if any(run.drops for run in runs):
        labels.append("link drop of the robot (in any run)")
        handles.append(Patch(color=DROP_COLOR, alpha=0.15, lw=0))
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 3),
               fontsize=8)
    return fig


def _modes_figure(runs: Sequence[Run]) -> Figure:
    """Per run, one row per robot: when it was in multi-robot mode; drops shaded."""
    fig, axes = new_figure(len(runs), 1, row_height=0.5 + 0.35 * max(
        len(run.robots) for run in runs))
    fig.suptitle("Multi-robot mode per robot (bars: linked, exchanging with neighbours)",
                 fontsize=11)
    for ax, run in zip(axes[:, 0], runs, strict=True):
        rows = {f"robot {k}": (s.timestep, s.multi) for k, s in run.robots.items()}
        plot_modes(ax, rows, [color_of(i) for i in range(len(rows))],
                   title=run.label if len(runs) > 1 else None)
        shade_drops(ax, run.drops, label=None)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0, 0].set_xlim(-0.5, max(run.timesteps for run in runs) - 0.5)
    for ax in axes[:-1, 0]:
        ax.set_xlabel("")
    return fig


def write_run_figures(runs: Sequence[Run], out: Path) -> list[tuple[str, Path]]:
    """The report's figures of one run (lines per robot) or of several (a panel per
    robot, lines per run), as (title, PNG path) pairs."""
    written = []
    for spec in RUN_FIGURES:
        fig = _run_figure(runs[0], spec) if len(runs) == 1 else _overlay_figure(runs, spec)
        written.append((spec.title, save(fig, out / f"{spec.stem}.png")))
    written.append(("Multi-robot mode per robot", save(_modes_figure(runs), out / "modes.png")))
    return written


def write_compare_figures(rows: Sequence[Mapping[str, Any]], out: Path) -> list[Path]:
    """One PNG per figure of a comparison table (``cslam.compare.table`` rows: ``method``,
    ``iterations`` ("" for baselines), and per figure its mean, ``_ci95`` and ``_n``),
    named ``compare_<figure>.png``. Figures no row has a value for are left out."""
    names = [k for k in (rows[0] if rows else {}) if f"{k}_ci95" in rows[0]]
    written = []
    for name in names:
        fig, axes = new_figure(1, 1, width=6.5, row_height=3.6)
        if plot_compare(axes[0, 0], rows, name):
            fig.suptitle(f"{COMPARE_LABELS.get(name, name)} by method "
                         "(mean and 95% interval over seeds)", fontsize=10)
            written.append(save(fig, out / f"compare_{name}.png"))
    return written
