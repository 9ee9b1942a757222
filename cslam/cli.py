"""The `cslam` command line: one parser per subcommand, each handed to a typed function.

Errors a user can cause (a bad scenario, a results folder that already holds results)
end in one line on stderr and exit code 2; Ctrl-C ends with 130 after what was finished
has been written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cslam import __version__

if TYPE_CHECKING:
    from rich.console import Console

    from world.scenario import Scenario

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UserError(Exception):
    """A mistake in what the user asked for; the message is shown as is."""


def stdout_console() -> Console:
    """The console for results: 120 columns when stdout is not a terminal, so that the
    summary table stays readable in logs and pipes."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=120)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run a scenario (`sim`, later `run`)."""
    p.add_argument("--scenario", default="paper",
                   help="a scenario file, or the name of a shipped one (default: paper)")
    p.add_argument("--method", choices=["single", "no-consensus", "weight", "posterior"],
                   help="consensus method (default: the scenario's)")
    p.add_argument("--iterations", type=int, help="consensus iterations at most (lambda)")
    p.add_argument("--particles", type=int, help="particles per robot")
    p.add_argument("--steps", type=int, help="observation timesteps at most")
    p.add_argument("--seed", type=int, help="random seed of the run")
    p.add_argument("--association", choices=["known", "unknown"],
                   help="landmark data association")
    p.add_argument("--out", type=Path, help="results folder (default: "
                   "results/<scenario>-<method>-<seed>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary table")


def resolve_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario named by the options, with the command-line overrides applied."""
    from world.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        return scenario.with_overrides(
            method=args.method, iterations=args.iterations, particles=args.particles,
            steps=args.steps, seed=args.seed, association=args.association)
    except ScenarioError as err:
        raise UserError(str(err)) from None


def results_dir(out: Path | None, name: str, method: str, seed: int) -> Path:
    """The results folder to write: ``out``, or a fresh one under results/."""
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path("results") / f"{name}-{method}-{seed}-{stamp}"
    if (out / "metrics.csv").exists():
        raise UserError(f"{out} already holds results; choose another --out")
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} exists and is not a folder; choose another --out")
    return out


def cmd_sim(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from cslam.sim import simulate
    from cslam.summary import summary_table

    scenario = resolve_scenario(args)
    out = results_dir(args.out, scenario.name, scenario.consensus.method, scenario.seed)
    console = Console(stderr=True, quiet=args.quiet)
    with Progress("[progress.description]{task.description}", BarColumn(),
                  MofNCompleteColumn(), TimeElapsedColumn(), console=console,
                  transient=True, disable=args.quiet) as progress:
        task = progress.add_task(
            f"{scenario.name} · {scenario.consensus.method}", total=scenario.steps)
        summary = simulate(scenario, out,
                           on_step=lambda t: progress.update(task, completed=t + 1))
    if not args.quiet:
        out_console = stdout_console()
        out_console.print(summary_table(summary))
        out_console.print(f"results in {out}  ({summary['totals'].get('wall_s', 0):.1f} s)")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from cslam.compare import METHODS, grid, parse_seeds, run_grid, table, write_table

    methods = list(METHODS) if args.methods == "all" else args.methods.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise UserError(f"--methods: unknown method {bad[0]!r} (choose from {', '.join(METHODS)}"
                        " or all)")
    try:
        iterations = [int(x) for x in args.iterations.split(",")]
        seeds = parse_seeds(args.seeds)
    except ValueError as err:
        raise UserError(f"--iterations/--seeds: {err}") from None
    if any(i < 1 for i in iterations):
        raise UserError("--iterations: counts must be at least 1")
    scenario = resolve_scenario(argparse.Namespace(
        scenario=args.scenario, method=None, iterations=None, particles=args.particles,
        steps=args.steps, seed=None, association=args.association))
    cells = grid(methods, iterations, seeds)
    console = Console(stderr=True, quiet=args.quiet)
    with Progress("[progress.description]{task.description}", BarColumn(),
                  MofNCompleteColumn(), TimeElapsedColumn(), console=console,
                  disable=args.quiet) as progress:
        task = progress.add_task("compare", total=len(cells))
        results = run_grid(scenario, cells, args.out, args.jobs,
                           on_done=lambda c: progress.advance(task))
    csv_path, md_path = write_table(table(results), args.out)
    if not args.quiet:
        stdout_console().print(md_path.read_text())
        stdout_console().print(f"table in {md_path} and {csv_path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cslam", description="Distributed multi-robot FastSLAM with consensus.")
    parser.add_argument("--version", action="version", version=f"cslam {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sim = sub.add_parser("sim", help="run the world and all agents in one process",
                         description="Run a scenario with the world and every agent in one "
                         "process, in lock-step, and write a results folder.")
    add_run_options(sim)
    sim.set_defaults(func=cmd_sim)
    cmp = sub.add_parser("compare", help="run a grid of methods x iterations x seeds",
                         description="Run every method at every iteration count for every "
                         "seed with the one-process driver, and tabulate mean and 95% interval.")
    cmp.add_argument("--scenario", default="paper", help="scenario file or shipped name")
    cmp.add_argument("--methods", default="all", help="comma-separated methods, or all")
    cmp.add_argument("--iterations", default="5,10,15,20",
                     help="comma-separated iteration counts for weight and posterior")
    cmp.add_argument("--seeds", default="1-10", help="seeds, e.g. 1-10 or 1,4,7")
    cmp.add_argument("--particles", type=int, help="particles per robot")
    cmp.add_argument("--steps", type=int, help="observation timesteps at most")
    cmp.add_argument("--association", choices=["known", "unknown"])
    cmp.add_argument("--jobs", type=int, default=max(1, os.cpu_count() or 1),
                     help="processes in parallel (default: every core)")
    cmp.add_argument("--out", type=Path, default=Path("results/compare"),
                     help="folder for the runs and the table (finished runs are reused)")
    cmp.add_argument("--quiet", action="store_true")
    cmp.set_defaults(func=cmd_compare)
    return parser


def launch(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a subcommand, turning the errors a user can cause into one line and a code."""
    try:
        return func(args)
    except UserError as err:
        print(f"cslam: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cslam: interrupted; finished timesteps are written", file=sys.stderr)
        return EXIT_INTERRUPTED


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    sys.exit(launch(args.func, args))
