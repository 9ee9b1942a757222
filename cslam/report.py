"""`cslam report DIR [DIR ...]`: PNG figures and a report.md for results folders.

One folder gives the paper's figures 4-7 (map error, mapping coverage, localisation
error, processing time) and the communication load, one line per robot; several
folders are overlaid, a panel per robot and a line per run. Link-drop periods are
shaded. report.md holds the summary table (a row per robot, or per run) and embeds the
figures by relative path.

This module imports only the standard library at load time (the CLI builds its parser
from it on every command); numpy and matplotlib are loaded when a report is written.
"""

from __future__ import annotations

import argparse
import math
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cslam.results import Run

FIGURE_DIR = "figures"


class ReportError(Exception):
    """Results that cannot be reported on (a missing folder, a folder that holds no
    results, a file that cannot be read); the message is one line naming the path."""


def default_out(dirs: Sequence[Path]) -> Path:
    """Where a report goes by default: into the results folder itself, or for several
    folders into ``report/`` next to the first."""
    return dirs[0] if len(dirs) == 1 else dirs[0].parent / "report"


def write_report(dirs: list[Path], out: Path) -> Path:
    """Read the results folders ``dirs``, write the figures to ``out/figures/`` and
    ``out/report.md``; return the path of report.md. Raises ``ReportError``."""
    from cslam.plots import write_run_figures
    from cslam.results import label_runs, load_run

    if not dirs:
        raise ReportError("no results folder given")
    runs = [load_run(Path(d)) for d in dirs]
    label_runs(runs)
    if out.exists() and not out.is_dir():
        raise ReportError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        figures = write_run_figures(runs, out / FIGURE_DIR)
        path = out / "report.md"
        path.write_text(markdown(runs, figures, out))
    except OSError as err:
        raise ReportError(f"{out}: cannot write the report: {err}") from None
    return path


# ---------------------------------------------------------------------- markdown

def _num(v: float | None, digits: int) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.{digits}f}"


def _mean(values: list[Any]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _cell(text: str) -> str:
    return text.replace("|", r"\|")


def _table(head: list[str], rows: list[list[str]], text_columns: int = 1) -> list[str]:
    """A markdown table; columns after the first ``text_columns`` are right-aligned."""
    align = ["---"] * text_columns + ["---:"] * (len(head) - text_columns)
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines


def _figures_row(name: str, stats: list[dict[str, Any]], aligned: bool,
                 full: str) -> list[str]:
    """A table row from per-robot summaries (one robot, or every robot of a run)."""
    from cslam.summary import human_bytes

    def mean(key: str) -> float | None:
        return _mean([s.get(key) for s in stats])

    row = [name, _num(mean("map_error_m"), 3)]
    if aligned:
        row.append(_num(mean("map_error_aligned_m"), 3))
    row += [_num(mean("ate_rmse_m"), 3), _num(mean("coverage"), 0 if len(stats) == 1 else 1),
            full, _num(mean("compute_ms_median"), 1), _num(mean("wait_ms_median"), 1),
            human_bytes(sum(s.get("bytes_sent") or 0 for s in stats)),
            human_bytes(sum(s.get("bytes_recv") or 0 for s in stats))]
    return row


def _full(stats: list[dict[str, Any]]) -> str:
    """``3/4 by 412``: robots with full coverage and the timestep the last got there."""
    steps = [s["full_coverage_step"] for s in stats if s.get("full_coverage_step") is not None]
    text = f"{len(steps)}/{len(stats)}"
    return f"{text} by {max(steps)}" if steps else text


def summary_table(runs: Sequence[Run]) -> list[str]:
    """The markdown summary table: per robot for one run (and a mean / total row), one
    row per run (robot means, byte totals) for several."""
    per_run = [list(run.robot_summary().items()) for run in runs]
    aligned = any(s.get("map_error_aligned_m") is not None for p in per_run for _, s in p)
    head = ["robot" if len(runs) == 1 else "run", "map error (m)"]
    if aligned:
        head.append("aligned map error (m)")
    head += ["ATE (m)", "coverage", "full coverage at", "compute ms (median)",
             "wait ms (median)", "sent", "received"]
    if len(runs) == 1:
        rows = [_figures_row(k, [s], aligned, str(s.get("full_coverage_step") or "-"))
                for k, s in per_run[0]]
        stats = [s for _, s in per_run[0]]
        rows.append(_figures_row("mean / total", stats, aligned, _full(stats)))
    else:
        rows = []
        for run, items in zip(runs, per_run, strict=True):
            stats = [s for _, s in items]
            rows.append(_figures_row(run.label, stats, aligned, _full(stats)))
    return _table(head, rows)


FAIR_COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("ate_aligned_m", "aligned ATE (m)", 3),
    ("ate_aligned_run_m", "aligned ATE, whole run (m)", 3),
    ("rpe_trans_1s_m", "RPE 1 s (m)", 3),
    ("rpe_rot_1s_deg", "RPE 1 s (°)", 2),
    ("rpe_trans_10s_m", "RPE 10 s (m)", 3),
    ("rpe_rot_10s_deg", "RPE 10 s (°)", 2),
    ("spurious", "spurious", None),
    ("nees_pose", "pose NEES", 1),
    ("nees_pose_in95", "in 95%", 2),
    ("nees_landmarks", "landmark NEES", 1),
    ("nees_landmarks_in95", "in 95%", 2),
)
"""The frame-fair table's columns: summary.json key, header, decimals (None: a count,
whole for one robot, one decimal for a mean)."""


def fair_table(runs: Sequence[Run]) -> list[str]:
    """The markdown table of frame-fair figures, laid out as ``summary_table``; empty if
    no run has them (runs without summary.json have none)."""
    per_run = [[s for _, s in run.robot_summary().items()] for run in runs]
    if not any(s.get(key) is not None for p in per_run for s in p
               for key, _, _ in FAIR_COLUMNS):
        return []

    def row(name: str, stats: list[dict[str, Any]]) -> list[str]:
        return [name, *(_num(_mean([s.get(key) for s in stats]),
                             digits if digits is not None else int(len(stats) > 1))
                        for key, _, digits in FAIR_COLUMNS)]

    head = ["robot" if len(runs) == 1 else "run", *(h for _, h, _ in FAIR_COLUMNS)]
    if len(runs) == 1:
        items = list(runs[0].robot_summary().items())
        rows = [row(k, [s]) for k, s in items] + [row("mean", per_run[0])]
    else:
        rows = [row(run.label, stats) for run, stats in zip(runs, per_run, strict=True)]
    return _table(head, rows)


def _link(path: Path, out: Path) -> str:
    return Path(os.path.relpath(path, out)).as_posix()


def _runs_table(runs: Sequence[Run], out: Path) -> list[str]:
    rows = [[run.label, f"`{_link(run.folder, out)}`", run.scenario or "-",
             run.association or "-", run.method,
             str(run.iterations) if run.iterates else "-",
             str(run.seed if run.seed is not None else "-"), str(run.timesteps),
             "yes" if run.finished else "no (no summary.json)"] for run in runs]
    return _table(["run", "folder", "scenario", "association", "method", "iterations",
                   "seed", "timesteps", "finished"], rows, text_columns=5)


def _drops_text(run: Run) -> str:
    if not run.drops:
        return "no link drops"
    return "link drops: " + ", ".join(f"{p.label} at timesteps {p.start}–{p.end - 1}"
                                      for p in run.drops)


def _events_text(run: Run) -> str:
    counts = Counter(e.get("kind") for e in run.events)
    kinds = ("join", "leave", "drop", "restore", "rejected")
    return "events: " + ", ".join(f"{counts[k]} {k}" for k in kinds)


def markdown(runs: Sequence[Run], figures: list[tuple[str, Path]], out: Path) -> str:
    """report.md: what was run, the summary table, drops and events, and the figures
    (linked relative to ``out``, the folder of report.md)."""
    title = f"Report: {runs[0].label}" if len(runs) == 1 else f"Comparison of {len(runs)} runs"
    lines = [f"# {title}", "", *_runs_table(runs, out), "", "## Summary", "",
             *summary_table(runs), "",
             "Map error and coverage are those of the last timestep; ATE is the position "
             "RMSE over the run; bytes are the consensus traffic, in total.", ""]
    fair = fair_table(runs)
    if fair:
        lines += ["Frame-fair figures, which the anchor's drift at a robot's joining does "
                  "not enter: ATE after the best SE(2) fit of the trajectory to the truth, "
                  "over the run after the robot's last frame change and over the whole run; "
                  "RMSE of the relative pose error over pose pairs 1 s and 10 s apart (none "
                  "across a frame change); spurious landmarks of the final map; NEES of "
                  "the pose (mean over timesteps, 3 dof) and of the final map's matched "
                  "landmarks (2 dof), with the fraction inside the 95% chi-square band.",
                  "",
                  *fair, ""]
    if not all(run.finished for run in runs):
        lines += ["Runs without summary.json did not finish: their figures come from "
                  "metrics.csv, and the aligned map error and the frame-fair figures are "
                  "unknown.", ""]
    lines += ["## Links and events", ""]
    lines += [f"- {run.label}: {_drops_text(run)}; {_events_text(run)}" for run in runs]
    lines += ["", "Link-drop periods are shaded in the figures.", "", "## Figures", ""]
    for title, path in figures:
        lines += [f"### {title}", "", f"![{title}]({_link(path, out)})", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------- command line

def cmd_report(args: argparse.Namespace) -> int:
    """The `report` subcommand: write the report, print where it is."""
    from cslam.cli import UserError

    dirs = list(args.dirs)
    try:
        path = write_report(dirs, args.out if args.out is not None else default_out(dirs))
    except ReportError as err:
        raise UserError(str(err)) from None
    print(f"report in {path}")
    return 0


def add_report_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the `report` subcommand to the CLI's subparsers (its ``func`` is
    ``cmd_report``); returns its parser."""
    p = sub.add_parser("report", help="figures and report.md for results folders",
                       description="Write PNG figures (map error, coverage, localisation "
                       "error, processing time, communication load; link drops shaded) "
                       "and a report.md with the summary table. Several folders are "
                       "overlaid, method against method.")
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="results folders")
    p.add_argument("--out", type=Path, metavar="OUTDIR",
                   help="where to write report.md and figures/ (default: the folder "
                        "itself, or report/ next to the first of several)")
    p.set_defaults(func=cmd_report)
    return p
