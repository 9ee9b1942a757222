"""`cslam bench`: what the filter, the consensus and the runtime cost, as medians with min
and max, written as JSON and a PNG of the scaling curves (the measurements are in
``cslam.measure``, imported only when a bench runs).

    cslam bench                       # the full set (about an hour on 2 cores)
    cslam bench --quick --json b.json # a reduced set in under 10 minutes
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any


def _spread(ax: Any, xs: list[int], series: list[dict[str, float]], **style: Any) -> None:
    """Medians with bars from min to max."""
    med = [s["median"] for s in series]
    err = [[m - s["min"] for m, s in zip(med, series, strict=True)],
           [s["max"] - m for m, s in zip(med, series, strict=True)]]
    ax.errorbar(xs, med, yerr=err, capsize=3, **style)


def scaling_figure(result: dict[str, Any], path: Path) -> Path:
    """Wall seconds per timestep and real-time factor against the robot count, for
    separate teams (``scaling_detail``) and, if measured, one team
    (``scaling_one_team_detail``) and separate runs at once (``scaling_apart_detail``,
    wall seconds only)."""
    from cslam.plots import new_figure, save

    fig, axes = new_figure(1, 2, width=9.0, row_height=3.2)
    robots = sorted(int(k) for k in result["scaling_detail"])
    curves = [("separate teams of 4", result["scaling_detail"])]
    if "scaling_one_team_detail" in result:
        curves.append(("one team", result["scaling_one_team_detail"]))
    for label, detail in curves:  # a robot count whose runs all failed is not there
        ks = sorted(int(k) for k in detail)
        for ax, key in ((axes[0, 0], "wall_s_per_timestep"), (axes[0, 1], "realtime_factor")):
            _spread(ax, ks, [detail[str(k)][key] for k in ks], marker="o", label=label)
    for ax, label in ((axes[0, 0], "wall s per timestep"), (axes[0, 1], "real-time factor")):
        ax.set_xlabel("robots")
        ax.set_ylabel(label)
        ax.set_xticks(robots)
        ax.grid(alpha=0.3)
    apart = result.get("scaling_apart_detail", {})
    if apart:  # separate runs at once: only the wall time per timestep of each
        ks = sorted(int(k) for k in apart)
        _spread(axes[0, 0], ks, [apart[str(k)] for k in ks], marker="s", linestyle=":",
                label="separate 4-robot runs at once")
    first = result["scaling_detail"][str(robots[0])]["wall_s_per_timestep"]["median"]
    axes[0, 0].plot(robots, [first * k / robots[0] for k in robots], "--", color="grey",
                    label=f"linear from {robots[0]}")
    axes[0, 0].legend()
    fig.suptitle("cslam run, lock-step, on this machine")
    return save(fig, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cslam bench", description=__doc__.split("\n\n")[0])
    add_bench_arguments(p)
    return bench(p.parse_args(argv))


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a reduced set, under 10 minutes")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the figures here "
                   "(default: bench.json)")
    p.add_argument("--png", type=Path, metavar="FILE", help="the scaling curves (default: "
                   "next to the JSON file, .png)")


def writable(path: Path, option: str) -> None:
    """Raise ``UserError`` unless ``path`` can be written: checked before the bench, so
    that minutes of measuring are not lost to a mistyped folder."""
    from cslam.cli import UserError

    folder = path.parent
    if path.is_dir():
        raise UserError(f"{option} {path}: is a folder; name a file")
    if not folder.is_dir():
        raise UserError(f"{option} {path}: no folder {folder}; create it or choose another")
    if not os.access(folder, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise UserError(f"{option} {path}: not writable; choose another file")


def bench(args: argparse.Namespace) -> int:
    """Measure, and write what was measured: all of it, or on Ctrl-C what was done by
    then (then ``KeyboardInterrupt`` goes on up). A run that failed is left out and
    listed; the exit code is then 1."""
    from cslam.measure import run_bench

    path = args.json or Path("bench.json")
    png = args.png or path.with_suffix(".png")
    writable(path, "--json")
    writable(png, "--png")
    result: dict[str, Any] = {}
    try:
        run_bench(args.quick, result)
    except KeyboardInterrupt:
        path.write_text(json.dumps({**result, "interrupted": True}, indent=2))
        print(f"cslam bench: the figures measured so far are in {path}", file=sys.stderr)
        raise
    path.write_text(json.dumps(result, indent=2))
    written = [str(path)]
    if result.get("scaling_detail"):
        written.append(str(scaling_figure(result, png)))
    print(f"figures in {' and '.join(written)}")
    if result["failed"]:
        print(f"cslam bench: {len(result['failed'])} run(s) failed and are left out (listed "
              f"under \"failed\" in {path})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
