"""Does cooperation help a robot? Each method against a robot alone, on the frame-fair
figures as well as the paper's.

    python benchmarks/cooperation.py [--seeds 1-10] [--methods single,posterior,weight]
                                     [--association unknown|known] [--iterations 20]
                                     [--scenario paper | --dataset PATH [--duration S]]
                                     [--steps N] [--jobs 2] [--out DIR] [--json FILE]

Each (method, seed) is a `cslam sim` run (``cslam.compare.run_grid``: the one-process
driver in spawned worker processes, ``--jobs`` at a time). The table gives per method
the mean and 95% t-interval over the seeds of each run's robot mean of: spurious
landmarks in the final map, the map error after the best rigid fit
(``map_error_aligned_m``), the aligned ATE after the robot's last frame change
(``ate_aligned_m``), the anchor-frame ATE (``ate_rmse_m``) and the map error (40)
(``map_error_m``). The anchor-frame figures carry the anchor's drift at each robot's
joining, which no robot can observe; the aligned ones do not. With ``single`` among the
methods, it then gives per seed the ratio of each other method's mean aligned ATE to
single's, and how many seeds were more than 10% worse than single.

With ``--out`` the runs' results folders are kept there, and a run whose folder holds
a summary.json is not run again; without it they go to a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any, NoReturn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cslam.bench import writable  # noqa: E402
from cslam.cli import UserError, resolve_scenario  # noqa: E402
from cslam.compare import (  # noqa: E402
    METHODS,
    Cell,
    grid,
    interval,
    parse_seeds,
    robot_mean,
    run_grid,
)

FIGURES = ("spurious", "map_error_aligned_m", "ate_aligned_m", "ate_rmse_m", "map_error_m")
"""summary.json's per-robot figures in the table, each as the run's robot mean."""
PROG = "benchmarks/cooperation.py"
BASELINE = "single"
WORSE = 1.1  # a ratio above this is "more than 10% worse than single"


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def methods_arg(text: str) -> list[str]:
    methods = list(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise argparse.ArgumentTypeError(
            f"unknown method {bad[0]!r} (choose from {', '.join(METHODS)})" if bad
            else "no method given")
    return methods


def seeds_arg(text: str) -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected seeds like 1-10 or 1,4,7: {err}") from None


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=seeds_arg, default=parse_seeds("1-10"),
                   help="seeds, e.g. 1-10 or 1,4,7 (default: 1-10)")
    p.add_argument("--methods", type=methods_arg, default=["single", "posterior", "weight"],
                   help="comma-separated methods (default: single,posterior,weight)")
    p.add_argument("--association", choices=["known", "unknown"], default="unknown",
                   help="landmark data association (default: unknown)")
    p.add_argument("--iterations", type=positive_int, default=20,
                   help="consensus iterations of weight and posterior (default: 20)")
    p.add_argument("--scenario", default="paper",
                   help="a scenario file, or the name of a shipped one (default: paper)")
    p.add_argument("--dataset", type=Path, metavar="PATH",
                   help="replay a recorded dataset folder (UTIAS MRCLAM) instead")
    p.add_argument("--duration", type=float, metavar="S",
                   help="with --dataset: seconds of the recording to replay")
    p.add_argument("--steps", type=positive_int, help="observation timesteps at most")
    p.add_argument("--jobs", type=positive_int, default=2,
                   help="runs at a time (default: 2)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="keep the runs' results folders here (finished runs are reused)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures here")
    args = p.parse_args(argv)
    if args.duration is not None and args.duration <= 0:
        p.error(f"--duration: must be more than 0 s, got {args.duration:g}")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        p.error(f"--out {args.out}: exists and is not a folder")
    try:
        if args.json is not None:
            writable(args.json, "--json")
        args.scenario = resolve_scenario(argparse.Namespace(
            scenario=args.scenario, dataset=args.dataset, duration=args.duration,
            method=None, iterations=None, particles=None, steps=args.steps, seed=None,
            association=args.association))
    except UserError as err:
        p.error(str(err))
    return args


def figures(results: dict[Cell, dict], methods: list[str],
            seeds: list[int]) -> dict[str, Any]:
    """Per method: each figure's per-seed values (None where a run had none) and their
    mean, 95% half-width and count; per method but single, the per-seed ratio of its
    mean aligned ATE to single's and the seeds more than 10% worse."""
    by = {(c.method, c.seed): s for c, s in results.items()}
    out: dict[str, Any] = {"methods": {}, "ratio_to_single": {}}
    for m in methods:
        table = {}
        for name in FIGURES:
            values = [robot_mean(name)(by[m, s]) for s in seeds]
            mean, half, n = interval(values)
            table[name] = {"mean": _plain(mean), "ci95": _plain(half), "n": n,
                           "per_seed": [_plain(v) for v in values]}
        out["methods"][m] = table
    if BASELINE not in methods:
        return out
    base = out["methods"][BASELINE]["ate_aligned_m"]["per_seed"]
    for m in methods:
        if m == BASELINE:
            continue
        mine = out["methods"][m]["ate_aligned_m"]["per_seed"]
        ratios = [a / b if a is not None and b else None
                  for a, b in zip(mine, base, strict=True)]
        out["ratio_to_single"][m] = {
            "per_seed": ratios, "n": sum(r is not None for r in ratios),
            "worse_than_single_10pct": sum(r is not None and r > WORSE for r in ratios)}
    return out


def _plain(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _shown(f: dict[str, Any], seeds: int) -> str:
    """``1.234 [1.100, 1.368]``: mean and 95% interval; ``(n)`` where fewer seeds had it."""
    if f["mean"] is None:
        return "-"
    text = f"{f['mean']:.3f}"
    if f["ci95"] is not None:
        text += f" [{f['mean'] - f['ci95']:.3f}, {f['mean'] + f['ci95']:.3f}]"
    return text + (f" ({f['n']})" if f["n"] < seeds else "")


def print_figures(figs: dict[str, Any], seeds: list[int]) -> None:
    width = max(len(m) for m in figs["methods"])
    cells = {m: [_shown(t[name], len(seeds)) for name in FIGURES]
             for m, t in figs["methods"].items()}
    widths = [max(len(name), *(len(c[i]) for c in cells.values()))
              for i, name in enumerate(FIGURES)]
    for m, row in [("method", list(FIGURES)), *cells.items()]:
        print((f"{m:<{width}}  " + "  ".join(
            f"{c:<{w}}" for c, w in zip(row, widths, strict=True))).rstrip())
    print("mean [95% t-interval] over seeds of each run's robot mean; (n) where fewer "
          "seeds had a value")
    if not figs["ratio_to_single"]:
        print(f"(no per-seed ratios: {BASELINE} is not among the methods)")
        return
    print(f"\naligned ATE / {BASELINE}'s, per seed:")
    print(f"{'seed':<{width}}  " + " ".join(f"{s:>5}" for s in seeds))
    for m, r in figs["ratio_to_single"].items():
        print(f"{m:<{width}}  " + " ".join(
            f"{v:5.2f}" if v is not None else f"{'-':>5}" for v in r["per_seed"]))
    for m, r in figs["ratio_to_single"].items():
        print(f"{m}: {r['worse_than_single_10pct']} of {r['n']} seeds more than 10% worse "
              f"than {BASELINE}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    scenario = args.scenario
    cells = grid(args.methods, [args.iterations], args.seeds)
    print(f"{scenario.name}, association {scenario.association}, {args.iterations} "
          f"iterations, {len(args.seeds)} seed(s), {len(cells)} runs, {args.jobs} at a time",
          flush=True)
    done = 0

    def on_done(cell: Cell) -> None:
        nonlocal done
        done += 1
        print(f"  {done}/{len(cells)} {cell.name}", flush=True)

    try:
        with tempfile.TemporaryDirectory(prefix="cooperation-") as tmp:
            out = args.out if args.out is not None else Path(tmp)
            results = run_grid(scenario, cells, out, args.jobs, on_done=on_done)
    except KeyboardInterrupt:
        kept = f"; finished runs are in {args.out}" if args.out is not None else ""
        print(f"{PROG}: interrupted{kept}", file=sys.stderr)
        return 130
    figs = figures(results, args.methods, args.seeds)
    print()
    print_figures(figs, args.seeds)
    if args.json is not None:
        meta = {"scenario": scenario.name, "association": scenario.association,
                "iterations": args.iterations, "seeds": args.seeds}
        args.json.write_text(json.dumps({**meta, **figs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
