"""What the data allow: the batch smoother (``cslam/smoother.py``) against FastSLAM on
the same runs, known association.

    python benchmarks/floor.py [--seeds 1-10] [--particles 25] [--scenario paper]

For every seed the scenario is simulated once with known association. Each robot alone:
its own data go to the smoother, and the same run goes through ``cslam sim --method
single`` (FastSLAM 1.0, the paper's filter). The group: every robot's data and their
detections of each other go to the smoother as one problem in the first robot's frame,
beside ``cslam sim --method posterior`` (20 iterations), whose robots all end in that
frame. Both are judged as DESIGN.md section 6 says: a map mapped into the world with the
true start of the robot whose frame it is in, matched to the true landmarks (map error
(40), and aligned: after the best rigid fit), and the ATE. The table gives means over
robots (FastSLAM, and the smoother alone) or over seeds (the group's one map) with their
95% t-interval; ``cost/res`` is the smoother's final cost per residual (about 1 when its
models fit the data).

A robot alone is smoothed twice, from dead reckoning and from the truth, and keeps the
answer of lower cost: the cost has more than one minimum, and the truth is only a start
(the answer is still the data's most probable one found; the choice is by cost). The
group is smoothed from the truth only (dead reckoning cannot place the other robots'
starts), so its figure is that of the minimum nearest the truth.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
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
from cslam.smoother import (
    Problem,
    Smoothed,
    initial_guess,
    joint_problem,
    problem,
    smooth,
)
from protocol.messages import SensorData, WorldInfo
from world.scenario import load_scenario
from world.simulation import World


@dataclass
class Run:
    """One simulated run: its world description, each robot's data and true poses
    (T, 3), and the filter's parameters."""

    info: WorldInfo
    data: dict[int, list[SensorData]]
    truth: dict[int, np.ndarray]
    params: FilterParams
    det_sigma: np.ndarray


def simulated(scenario_name: str, seed: int) -> Run:
    sc = load_scenario(scenario_name).with_overrides(seed=seed, association="known",
                                                      method="single")
    world = World(sc, f"floor-{seed}")
    data: dict[int, list[SensorData]] = {k: [] for k in world.robot_ids}
    poses = []
    while (ws := world.step()) is not None:
        poses.append(ws.truth.poses.copy())
        for k, sense in ws.sensor.items():
            data[k].append(sense)
    cfg = world.agent_config(world.robot_ids[0])
    truth = {k: np.array(poses)[:, i] for i, k in enumerate(world.robot_ids)}
    return Run(world.info(), data, truth, FilterParams.from_config(cfg),
               np.array([cfg.detect_sigma_range, cfg.detect_sigma_bearing,
                         cfg.detect_sigma_heading]))


def _judged(run: Run, frame_of: int, out: Smoothed, pose_of: dict[int, np.ndarray]
            ) -> dict[str, float]:
    """Map error, aligned map error and ATE (mean over the robots) of an answer in the
    frame of robot ``frame_of``."""
    info = run.info
    start = info.starts[list(info.robot_ids).index(frame_of)]
    lm = points_to_world(start, out.landmarks)
    ate = [ate_rmse(position_error(se2_to_world(start, out.at(of)), run.truth[k]))
           for k, of in pose_of.items()]
    return {"map_error": map_metrics(lm, info.landmarks, info.match_gate).mean_error,
            "aligned": aligned_map_error(lm, info.landmarks, info.match_gate),
            "ate": float(np.mean(ate)), "cost_per_residual": out.cost_per_residual}


def _truth_start(run: Run, frame_of: int, prob: Problem, pose_of: dict[int, np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The truth in the frame of robot ``frame_of``, as a start for the smoother."""
    local = inverse(run.info.starts[list(run.info.robot_ids).index(frame_of)])
    poses = {k: np.array([compose(local, x) for x in run.truth[k]]) for k in pose_of}
    return initial_guess(prob, pose_of, poses, points_to_world(local, run.info.landmarks))


def alone(run: Run) -> list[dict[str, float]]:
    """Each robot's own data, smoothed from two starts; the answer of lower cost."""
    rows = []
    for k, seq in run.data.items():
        t0 = time.perf_counter()
        prob, of = problem(seq, run.params)
        tries = [smooth(prob), smooth(prob, _truth_start(run, k, prob, {k: of}))]
        out = min(tries, key=lambda s: s.cost_per_residual)
        rows.append({**_judged(run, k, out, {k: of}), "seconds": time.perf_counter() - t0,
                     "truth_start_won": float(out is tries[1])})
    return rows


def group(run: Run) -> dict[str, float]:
    """Every robot's data and detections as one problem, smoothed from the truth."""
    t0 = time.perf_counter()
    prob, pose_of = joint_problem(run.data, run.params, run.det_sigma)
    anchor = min(run.data)
    out = smooth(prob, _truth_start(run, anchor, prob, pose_of))
    return {**_judged(run, anchor, out, pose_of), "seconds": time.perf_counter() - t0}


def fastslam(scenario_name: str, seed: int, method: str, particles: int
             ) -> list[dict[str, float]]:
    """FastSLAM (known association) on the same seed: each robot's final figures."""
    sc = load_scenario(scenario_name).with_overrides(
        seed=seed, association="known", method=method, particles=particles, iterations=20)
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
    rows: dict[str, list[dict[str, float]]] = {"single": [], "alone": [], "posterior": [],
                                               "group": []}
    for seed in parse_seeds(args.seeds):
        run = simulated(args.scenario, seed)
        new = {"single": fastslam(args.scenario, seed, "single", args.particles),
               "alone": alone(run),
               "posterior": fastslam(args.scenario, seed, "posterior", args.particles),
               "group": [group(run)]}
        for key, found in new.items():
            rows[key] += found
        print(f"seed {seed}: map error, alone: smoother "
              + " ".join(f"{r['map_error']:.2f}" for r in new["alone"])
              + ", FastSLAM " + " ".join(f"{r['map_error']:.2f}" for r in new["single"])
              + f"; group: smoother {new['group'][0]['map_error']:.2f}, posterior "
              + " ".join(f"{r['map_error']:.2f}" for r in new["posterior"]),
              file=sys.stderr, flush=True)
    print(f"\n{args.scenario}, known association, seeds {args.seeds}: mean ± 95% interval")
    print(f"{'':44s} {'map error (m)':>14s} {'aligned (m)':>14s} {'ATE (m)':>14s}")
    for name, key in ((f"each robot alone: FastSLAM 1.0 ({args.particles} p)", "single"),
                      ("each robot alone: batch smoother", "alone"),
                      (f"the group: posterior, 20 it. ({args.particles} p)", "posterior"),
                      ("the group: batch smoother", "group")):
        print(f"{name:44s} " + " ".join(f"{_cell([r[m] for r in rows[key]]):>14s}"
                                         for m in ("map_error", "aligned", "ate")))
    solo = rows["alone"]
    print(f"smoother: cost/res median alone "
          f"{statistics.median(r['cost_per_residual'] for r in solo):.2f}, group "
          f"{statistics.median(r['cost_per_residual'] for r in rows['group']):.2f}; "
          f"{statistics.median(r['seconds'] for r in solo):.1f} s per robot alone, "
          f"{statistics.median(r['seconds'] for r in rows['group']):.1f} s per group; "
          f"alone, the start at the truth lower in "
          f"{sum(r['truth_start_won'] for r in solo):.0f} of {len(solo)}")


if __name__ == "__main__":
    main()
