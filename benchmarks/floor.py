"""What the data allow: the batch smoother (``cslam/smoother.py``) against FastSLAM, on
each robot's own data of the same runs, known association, no communication.

    python benchmarks/floor.py [--seeds 1-10] [--particles 25] [--scenario paper]

For every seed the paper scenario is simulated once with known association; each
robot's data go to the smoother, and the same run goes through ``cslam sim --method
single`` (FastSLAM 1.0, the paper's filter). Both are judged as DESIGN.md section 6
says: the map mapped into the world with the robot's true start, matched to the true
landmarks (map error (40), and aligned: after the best rigid fit), and the ATE. The
table gives the mean over robots and seeds with the 95% t-interval; ``cost/res`` is the
smoother's final cost per residual (about 1 when its models fit the data).

The smoother starts twice, from dead reckoning and from the truth, and keeps the answer
of lower cost: its cost has more than one minimum, and the truth is only a start (the
answer is still the data's most probable one; the choice is by cost).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agents.fastslam import FilterParams
from agents.se2 import compose, inverse
from cslam.compare import interval, parse_seeds
from cslam.metrics import (
    aligned_map_error,
    ate_rmse,
    map_metrics,
    points_to_world,
    position_error,
    se2_to_world,
)
from cslam.sim import simulate
from cslam.smoother import initial_guess, problem, smooth
from world.scenario import load_scenario
from world.simulation import World


def smoother_rows(scenario_name: str, seed: int) -> list[dict[str, float]]:
    """The smoother's figures for every robot of one seed."""
    sc = load_scenario(scenario_name).with_overrides(seed=seed, association="known",
                                                      method="single")
    world = World(sc, f"floor-{seed}")
    data: dict[int, list] = {k: [] for k in world.robot_ids}
    truth = []
    while (ws := world.step()) is not None:
        truth.append(ws.truth.poses.copy())
        for k, sense in ws.sensor.items():
            data[k].append(sense)
    info = world.info()
    gate = info.match_gate
    rows = []
    for i, k in enumerate(world.robot_ids):
        params = FilterParams.from_config(world.agent_config(k))
        t0 = time.perf_counter()
        prob = problem(data[k], params)
        start = info.starts[i]
        # Two starts, the better answer by cost (the truth does not enter the choice).
        local = inverse(start)
        at_truth = initial_guess(
            prob, np.array([compose(local, x) for x in np.array(truth)[:, i]]),
            points_to_world(local, info.landmarks))
        tries = [smooth(prob), smooth(prob, at_truth)]
        out = min(tries, key=lambda s: s.cost_per_residual)
        seconds = time.perf_counter() - t0
        lm = points_to_world(start, out.landmarks)
        poses = se2_to_world(start, out.poses)
        rows.append({
            "map_error": map_metrics(lm, info.landmarks, gate).mean_error,
            "aligned": aligned_map_error(lm, info.landmarks, gate),
            "ate": ate_rmse(position_error(poses, np.array(truth)[:, i])),
            "cost_per_residual": out.cost_per_residual,
            "truth_start_won": float(out is tries[1]),
            "seconds": seconds,
        })
    return rows


def fastslam_rows(scenario_name: str, seed: int, particles: int) -> list[dict[str, float]]:
    """FastSLAM 1.0 (``single``, known association) on the same seed."""
    sc = load_scenario(scenario_name).with_overrides(
        seed=seed, association="known", method="single", particles=particles)
    with tempfile.TemporaryDirectory() as tmp:
        summary = simulate(sc, Path(tmp) / "run")
    return [{"map_error": r["map_error_m"], "aligned": r["map_error_aligned_m"],
             "ate": r["ate_rmse_m"]} for _, r in sorted(summary["robots"].items())]


def _cell(values: list[float]) -> str:
    mean, half, n = interval(values)
    return f"{mean:.2f} ± {half:.2f}" if n > 1 else f"{mean:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1-10", help="seeds, e.g. 1-10 or 1,3,5")
    ap.add_argument("--particles", type=int, default=25, help="FastSLAM's particles")
    ap.add_argument("--scenario", default="paper")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    smoothed: list[dict[str, float]] = []
    filtered: list[dict[str, float]] = []
    for seed in seeds:
        s_rows = smoother_rows(args.scenario, seed)
        f_rows = fastslam_rows(args.scenario, seed, args.particles)
        smoothed += s_rows
        filtered += f_rows
        print(f"seed {seed}: map error smoother "
              + " ".join(f"{r['map_error']:.2f}" for r in s_rows)
              + " | FastSLAM " + " ".join(f"{r['map_error']:.2f}" for r in f_rows),
              file=sys.stderr, flush=True)
    print(f"\n{args.scenario}, known association, each robot alone, seeds {args.seeds}: "
          f"mean ± 95% interval over {len(smoothed)} robots' runs")
    print(f"{'':28s} {'map error (m)':>14s} {'aligned (m)':>14s} {'ATE (m)':>14s}")
    for name, rows in ((f"FastSLAM 1.0, {args.particles} particles", filtered),
                       ("batch smoother", smoothed)):
        print(f"{name:28s} " + " ".join(f"{_cell([r[key] for r in rows]):>14s}"
                                         for key in ("map_error", "aligned", "ate")))
    print(f"smoother: cost/res median "
          f"{statistics.median(r['cost_per_residual'] for r in smoothed):.2f}, "
          f"{statistics.median(r['seconds'] for r in smoothed):.1f} s per robot, the start "
          f"at the truth lower in {sum(r['truth_start_won'] for r in smoothed):.0f} of "
          f"{len(smoothed)}")


if __name__ == "__main__":
    main()
