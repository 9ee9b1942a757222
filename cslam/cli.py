"""The `cslam` command line: one parser per subcommand, each handed to a typed function.

Errors a user can cause (a bad scenario, a results folder that already holds results)
end in one line on stderr and exit code 2; Ctrl-C ends with 130 after what was finished
has been written.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cslam import __version__

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress

    from cslam.live import Dashboard
    from world.scenario import Scenario

EXIT_USAGE = 2
MAX_ROBOT_ID = 1 << 20  # as in the messages
EXIT_INTERRUPTED = 130
WRITES_TIMESTEPS = {"sim", "run", "compare"}  # commands whose Ctrl-C keeps what finished


class UserError(Exception):
    """A mistake in what the user asked for; the message is shown as is."""


def stdout_console() -> Console:
    """The console for results: 120 columns when stdout is not a terminal, so that the
    summary table stays readable in logs and pipes."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=120)


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    """The scenario and its command-line overrides (`sim`, `run`, `world`)."""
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
    p.add_argument("--dataset", metavar="PATH", type=Path,
                   help="replay a recorded dataset folder (UTIAS MRCLAM format) instead "
                        "of simulating --scenario")
    p.add_argument("--duration", metavar="S", type=float,
                   help="with --dataset: seconds of the recording to replay (default: all)")


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run a scenario and write results (`sim`,
    `run`)."""
    add_scenario_options(p)
    p.add_argument("--out", type=Path, help="results folder (default: "
                   "results/<scenario>-<method>-<seed>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary table")


def resolve_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario named by the options, with the command-line overrides applied."""
    from world.replay import dataset_scenario
    from world.scenario import ScenarioError, load_scenario

    dataset = getattr(args, "dataset", None)
    duration = getattr(args, "duration", None)
    try:
        if dataset is not None:
            scenario = dataset_scenario(dataset, association=args.association,
                                        duration=duration, method=args.method)
        elif duration is not None:
            raise UserError("--duration goes with --dataset")
        else:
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
        task = progress.add_task(f"{scenario.name} · {scenario.consensus.method}", total=None)
        summary = simulate(scenario, out,
                           on_start=lambda info: progress.update(task, total=info.steps),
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
    rows = table(results)
    csv_path, md_path = write_table(rows, args.out)
    from cslam.plots import write_compare_figures

    write_compare_figures(rows, args.out)
    if not args.quiet:
        stdout_console().print(md_path.read_text())
        stdout_console().print(f"table in {md_path} and {csv_path}")
    return 0


DEFAULT_DEADLINE_S = 10.0  # lock-step: generous, so that a run gives the one-process result
REALTIME_DEADLINE_S = 0.1


def _run_id(text: str) -> str:
    from protocol.keys import check_run

    try:
        return check_run(text)
    except ValueError as err:
        raise UserError(f"--run: {err}") from None


def _deadline(args: argparse.Namespace) -> float:
    """The consensus deadline asked for, or the default of the stepping mode."""
    deadline = args.deadline
    if deadline is None:
        deadline = REALTIME_DEADLINE_S if getattr(args, "realtime", False) else DEFAULT_DEADLINE_S
    if deadline <= 0:
        raise UserError(f"--deadline must be > 0, got {deadline:g}")
    return float(deadline)


def _process_command(func: Callable[[argparse.Namespace], int]
                     ) -> Callable[[argparse.Namespace], int]:
    """A command of one process of a run: logging at ``--log-level``; Ctrl-C and SIGTERM
    end it (code 130) once what was finished is written; a Zenoh setup that fails, or a
    bad scenario, is one line and code 2."""

    @functools.wraps(func)
    def command(args: argparse.Namespace) -> int:
        import logging

        from protocol.bus import interrupt_on_signals
        from protocol.session import SessionError
        from world.scenario import ScenarioError

        interrupt_on_signals()
        logging.basicConfig(level=args.log_level.upper(), format="%(name)s: %(message)s")
        try:
            return func(args)
        except (SessionError, ScenarioError) as err:
            raise UserError(str(err)) from None
        except KeyboardInterrupt:
            logging.getLogger("cslam").info("interrupted")
            return EXIT_INTERRUPTED

    return command


def _session(args: argparse.Namespace) -> Any:
    """The Zenoh configuration of the options."""
    from protocol.session import config_from_args

    return config_from_args(args)


def _progress_bar(quiet: bool) -> Progress:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    return Progress("[progress.description]{task.description}", BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True, quiet=quiet), transient=True, disable=quiet)


def _print_summary(summary: dict[str, Any], out: Path) -> None:
    from cslam.summary import summary_table

    console = stdout_console()
    console.print(summary_table(summary))
    console.print(f"results in {out}  ({summary['totals'].get('wall_s', 0):.1f} s)")


def cmd_run(args: argparse.Namespace) -> int:
    import uuid

    from cslam.discovery import registered
    from cslam.launcher import plan, read_summary, run_children
    from protocol.bus import interrupt_on_signals

    interrupt_on_signals()
    scenario = resolve_scenario(args)
    out = results_dir(args.out, scenario.name, scenario.consensus.method, scenario.seed)
    run = _run_id(args.run or uuid.uuid4().hex[:8])
    if args.rate <= 0:
        raise UserError(f"--rate must be > 0, got {args.rate:g}")
    from world.replay import scenario_robot_ids
    from world.scenario import dump_scenario

    with tempfile.TemporaryDirectory(prefix="cslam-run-") as tmp:
        # The world gets the scenario as resolved here, overrides and dataset included.
        resolved = Path(tmp) / "scenario.toml"
        resolved.write_text(dump_scenario(scenario))
        world_options = [f"--scenario={resolved}"]
        if args.realtime:
            world_options += ["--realtime", f"--rate={args.rate:g}"]
        live = args.dashboard and not args.quiet
        children = plan(scenario_robot_ids(scenario), world_options, run, out.absolute(),
                        _deadline(args), args.zenoh_config,
                        progress=not (args.quiet or live), batch=not args.realtime)
        with registered(run, children.endpoint, out.absolute()):
            if live:
                with _run_dashboard(children.endpoint, run, args.zenoh_config,
                                    scenario_robot_ids(scenario)) as dashboard:
                    failures, fatal = run_children(children, dashboard)
            else:
                failures, fatal = run_children(children)
    for line in failures:
        print(f"cslam: warning: {line}", file=sys.stderr)
    summary = read_summary(out)
    if summary is None:
        raise UserError(f"the run wrote no results ({'; '.join(failures) or 'no reason'})")
    if not args.quiet:
        _print_summary(summary, out)
    return 1 if fatal else 0


@contextlib.contextmanager
def _run_dashboard(endpoint: str, run: str, zenoh_config: Path | None,
                   robot_ids: list[int]) -> Iterator[Dashboard]:
    """The live dashboard of the run `cslam run` is starting: its session connects to
    the world's endpoint as soon as the world listens there."""
    from cslam.launcher import HOST
    from cslam.live import Dashboard
    from protocol.bus import Bus
    from protocol.session import SessionError, build_config, connect_in_background

    try:
        config = build_config([endpoint], [f"tcp/{HOST}:0"], zenoh_config)
        connect_in_background(config)
        bus = Bus.open(config, run)
    except SessionError as err:
        raise UserError(f"dashboard: {err}") from None
    with bus, Dashboard(bus, stdout_console(), robot_ids) as dashboard:
        yield dashboard


@_process_command
def cmd_dashboard(args: argparse.Namespace) -> int:
    from cslam.discovery import open_run
    from cslam.live import Dashboard
    from protocol.session import SessionError

    with open_run(args.connect, args.run, args.listen, args.zenoh_config,
                  args.connect_timeout) as bus, Dashboard(bus, stdout_console()) as dashboard:
        until = time.monotonic() + args.connect_timeout
        while not dashboard.feed.over:
            if dashboard.feed.world is None and time.monotonic() > until:
                raise SessionError(f"no world of run {bus.run} within "
                                   f"{args.connect_timeout:g} s (has the run ended?)")
            dashboard.watch(0.1)
    return 0


@_process_command
def cmd_link(args: argparse.Namespace) -> int:
    from cslam.control import control_message, send_control
    from cslam.discovery import open_run

    if args.other == args.robot:
        raise UserError(f"a link joins two robots, got {args.robot} twice")
    robots = [args.robot] if args.other is None else [args.robot, args.other]
    duration = getattr(args, "duration", None) or 0.0  # restore has none
    with open_run(args.connect, args.run, args.listen, args.zenoh_config,
                  args.connect_timeout) as bus:
        answer = send_control(bus, control_message(bus.run, args.action, robots, duration),
                              args.connect_timeout)
    print(f"run {bus.run}: {answer}")
    return 0


@_process_command
def cmd_world(args: argparse.Namespace) -> int:
    from world.process import Stepping, serve
    from world.replay import load_world

    scenario = resolve_scenario(args)
    if args.rate <= 0:
        raise UserError(f"--rate must be > 0, got {args.rate:g}")
    stepping = Stepping(realtime=args.realtime, rate=args.rate, deadline_s=_deadline(args),
                        join_timeout_s=args.join_timeout, expect_recorder=args.expect_recorder)
    serve(load_world(scenario, _run_id(args.run)), stepping, _session(args))
    return 0


@_process_command
def cmd_agent(args: argparse.Namespace) -> int:
    from agents.process import serve

    serve(args.id, _run_id(args.run), _session(args), _deadline(args), args.join_timeout)
    return 0


@_process_command
def cmd_record(args: argparse.Namespace) -> int:
    from cslam.record import record

    if args.resume and args.out is None:
        raise UserError("--resume needs the --out folder to go on with")
    out = args.out if args.resume else None if args.out is None else results_dir(
        args.out, "", "", 0)
    with _progress_bar(quiet=not args.progress) as progress:
        task = progress.add_task(f"run {args.run}", total=None)
        out, summary = record(
            _run_id(args.run), _session(args), out,
            lambda info: results_dir(None, info.scenario, info.method, info.seed),
            args.join_timeout,
            on_progress=lambda done, total: progress.update(task, completed=done,
                                                             total=total),
            resume=args.resume)
    if summary is None or out is None:
        raise UserError(f"run {args.run}: the world never said what to record")
    if not args.quiet:
        _print_summary(summary, out)
    return 0


def _add_process_options(p: argparse.ArgumentParser) -> None:
    """Options of a process of a run started by hand: its run, logging and Zenoh."""
    from protocol.session import add_config_arguments

    p.add_argument("--run", default="default",
                   help="run id, the same in every process of a run (default: default)")
    p.add_argument("--log-level", default="info",
                   choices=["debug", "info", "warning", "error"])
    p.add_argument("--join-timeout", metavar="S", type=float, default=60.0,
                   help="how long to wait for the others of the run (default: 60)")
    add_config_arguments(p)


def _add_stepping_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--realtime", action="store_true",
                   help="keep the simulated clock; slow agents fall behind "
                        "(default: lock-step, reproducible)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="with --realtime: simulated seconds per wall second (default: 1)")
    _add_deadline_option(p, f"with --realtime {REALTIME_DEADLINE_S:g} s")


def _add_deadline_option(p: argparse.ArgumentParser, otherwise: str) -> None:
    p.add_argument("--deadline", metavar="S", type=float,
                   help="longest wait for neighbours in one consensus iteration (default: "
                        f"{DEFAULT_DEADLINE_S:g} s; {otherwise})")


def add_runtime_commands(sub: argparse._SubParsersAction) -> None:
    """The subcommands of the multi-process runtime: run, world, agent, record."""
    run = sub.add_parser("run", help="run the world, agents and recorder as processes",
                         description="Run a scenario with the world, one agent per robot "
                         "and the recorder as separate processes talking over Zenoh on "
                         "127.0.0.1, and write a results folder.")
    add_run_options(run)
    _add_stepping_options(run)
    run.add_argument("--run", help="run id (default: a fresh one)")
    run.add_argument("--zenoh-config", metavar="FILE", type=Path,
                     help="a Zenoh JSON5 configuration file for every process")
    run.add_argument("--dashboard", action=argparse.BooleanOptionalAction, default=True,
                     help="show the live dashboard (plain progress lines when stdout is "
                          "not a terminal); --no-dashboard shows a progress bar "
                          "(default: on)")
    run.set_defaults(func=cmd_run)

    world = sub.add_parser("world", help="the world process: scenario, clock, sensors",
                           description="Run the world of a scenario: publish each robot's "
                           "data per timestep, the ground truth for the recorder, and wait "
                           "for the agents (lock-step) or keep the clock (--realtime).")
    add_scenario_options(world)
    _add_stepping_options(world)
    world.add_argument("--expect-recorder", action="store_true",
                       help="also wait for a recorder before starting")
    _add_process_options(world)
    world.set_defaults(func=cmd_world)

    agent = sub.add_parser("agent", help="one robot's agent process",
                           description="Run robot K's filter and consensus; it gets its "
                           "configuration and data from the world of the run.")
    agent.add_argument("--id", type=int, required=True, metavar="K", help="the robot id")
    _add_deadline_option(agent, "give a short one when the world runs in real time")
    _add_process_options(agent)
    agent.set_defaults(func=cmd_agent)

    record = sub.add_parser("record", help="the recorder process: write a results folder",
                            description="Record a run's reports and ground truth into a "
                            "results folder, until the world leaves.")
    record.add_argument("--out", type=Path, help="results folder (default: "
                        "results/<scenario>-<method>-<seed>-<time>)")
    record.add_argument("--quiet", action="store_true", help="no summary table")
    record.add_argument("--resume", action="store_true",
                        help="go on with the --out folder of a recorder of this run that "
                             "was stopped or died: append, fill in the rows it missed")
    record.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="show a progress bar (default: on)")
    _add_process_options(record)
    record.set_defaults(func=cmd_record)


def _positive_id(text: str) -> int:
    """A robot id on the command line."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a robot id: {text!r}") from None
    if not 1 <= value <= MAX_ROBOT_ID:
        raise argparse.ArgumentTypeError(f"robot ids are 1 to {MAX_ROBOT_ID}, got {value}")
    return value


def _positive_seconds(text: str) -> float:
    """A duration on the command line: seconds, more than 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text}")
    return value


def _add_finding_options(p: argparse.ArgumentParser) -> None:
    """Options of a command that talks to a run: which one (by default, the run
    started on this machine), logging and Zenoh."""
    from protocol.session import add_config_arguments

    p.add_argument("--run", help="run id (default: the run at --connect, or the run "
                   "started on this machine)")
    p.add_argument("--log-level", default="warning",
                   choices=["debug", "info", "warning", "error"])
    add_config_arguments(p)


def add_watch_commands(sub: argparse._SubParsersAction) -> None:
    """The subcommands that watch a run or change it: dashboard, drop, restore."""
    finding = ("With no --connect, the run started on this machine by `cslam run`; "
               "with --connect ENDPOINT, the run there (--run ID if there are several).")
    dash = sub.add_parser("dashboard", help="the live dashboard of a run",
                          description="Show the live dashboard of a run until it ends "
                          "(plain progress lines when stdout is not a terminal). "
                          + finding)
    _add_finding_options(dash)
    dash.set_defaults(func=cmd_dashboard)
    for action, text in (("drop", "cut the radio link of two robots, or every link of "
                                  "one robot"),
                         ("restore", "give back a link cut by `cslam drop`")):
        p = sub.add_parser(action, help=text, description=f"{text[0].upper()}{text[1:]}, "
                           "from the world's next timestep; exits once the world has "
                           "done it. " + finding)
        p.add_argument("robot", type=_positive_id, metavar="A", help="a robot id")
        p.add_argument("other", type=_positive_id, metavar="B", nargs="?",
                       help="the robot at the link's other end (none: every link of A)")
        if action == "drop":
            p.add_argument("--for", dest="duration", type=_positive_seconds, metavar="S",
                           help="seconds of simulated time (default: until restored)")
        _add_finding_options(p)
        p.set_defaults(func=cmd_link, action=action)


def cmd_bench(args: argparse.Namespace) -> int:
    from cslam.bench import bench

    return bench(args)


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
    from cslam.report import add_report_parser

    add_report_parser(sub)
    bench = sub.add_parser("bench", help="measure the filter, consensus and runtime",
                           description="Measure what the filter, the consensus and the "
                           "runtime cost (medians with min and max), write them as JSON "
                           "and a PNG of the scaling curves.")
    from cslam.bench import add_bench_arguments

    add_bench_arguments(bench)
    bench.set_defaults(func=cmd_bench)
    add_runtime_commands(sub)
    add_watch_commands(sub)
    return parser


def launch(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a subcommand, turning the errors a user can cause into one line and a code."""
    try:
        return func(args)
    except UserError as err:
        print(f"cslam: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        done = ("; finished timesteps are written"
                if getattr(args, "command", None) in WRITES_TIMESTEPS else "")
        print(f"cslam: interrupted{done}", file=sys.stderr)
        return EXIT_INTERRUPTED


def main(argv: Sequence[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    sys.exit(launch(args.func, args))
