"""What the data allow: the batch smoother (``cslam/smoother.py``) against FastSLAM on
the same runs, known association.

    python benchmarks/floor.py [--seeds 1-10] [--particles 25] [--scenario paper]

For every seed the scenario is simulated once with known association. Each robot alone:
its own data go to the smoother, and the same run goes through ``cslam sim --method
single`` (FastSLAM 1.0, the paper's filter). The group: every robot's data and their
detections of each other go to the smoother as one problem in the first robot's frame,
beside ``cslam sim --method posterior`` (20 iterations), whose robots all end in that
frame, their figures averaged per seed (they share one map). All are judged as DESIGN.md
section 6 says: a map mapped into the world with the true start of the robot whose
frame it is in, matched to the true landmarks (map error (40), and aligned: after the
best rigid fit), and the ATE; the smoother's map also by true id, plain and after the
best rigid fit (a turned map's landmarks can fall out of the matching's gate or pair
with the wrong true ones). The table gives means over the robots' runs (alone) or over
the seeds (the group) with their 95% t-interval, and the smoother's final cost per
degree of freedom (about 1 when its models fit the data).

A robot alone is smoothed from dead reckoning, the group from the robots' own answers
placed in robot 1's frame by their detections (``smoother.group_start``): neither start
uses the truth. Both are smoothed from the truth too, and the last line says how often
that found a more probable answer.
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
    rigid_fit_error,
    se2_to_world,
)
from cslam.sim import simulate
from cslam.smoother import (
    Problem,
    Smoothed,
    group_start,
    initial_guess,
    joint_problem,
    problem,
    smooth,
)
from protocol.messages import SensorData, WorldInfo
from world.scenario import ScenarioError, load_scenario
from world.simulation import World

SAME_COST = 1e-6  # two answers whose costs differ by less than this share are one


@dataclass
class Run:
    """One simulated run: its world description, each robot's data and true poses
    (T, 3), the filter's parameters and the detection noise (3,)."""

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
    frame of robot ``frame_of``; and the map error by true id, plain and after the best
    rigid fit (the gated matching of (40) can pair a turned map's landmarks with the
    wrong true ones, or leave them out)."""
    info = run.info
    start = info.starts[list(info.robot_ids).index(frame_of)]
    lm = points_to_world(start, out.landmarks)
    ate = [ate_rmse(position_error(se2_to_world(start, out.at(of)), run.truth[k]))
           for k, of in pose_of.items()]
    truth = info.landmarks[out.ids]
    return {"map_error": map_metrics(lm, info.landmarks, info.match_gate).mean_error,
            "aligned": aligned_map_error(lm, info.landmarks, info.match_gate),
            "ate": float(np.mean(ate)), "by_id": float(np.hypot(*(lm - truth).T).mean()),
            "aligned_by_id": rigid_fit_error(lm, truth),
            "cost_per_dof": out.cost_per_dof}


def _truth_start(run: Run, frame_of: int, prob: Problem, pose_of: dict[int, np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The truth in the frame of robot ``frame_of``, as a start for the smoother."""
    local = inverse(run.info.starts[list(run.info.robot_ids).index(frame_of)])
    poses = {k: np.array([compose(local, x) for x in run.truth[k]]) for k in pose_of}
    return initial_guess(prob, pose_of, poses, points_to_world(local, run.info.landmarks))


def alone(run: Run) -> tuple[list[dict[str, float]],
                             dict[int, tuple[Smoothed, np.ndarray]]]:
    """Each robot's own data, smoothed from dead reckoning; and from the truth, to see
    whether that finds a more probable answer (``truth_start_lower``: by more than
    ``SAME_COST`` of the cost).  ->  the rows, and each robot's answer and pose_of."""
    rows, answers = [], {}
    for k, seq in run.data.items():
        t0 = time.perf_counter()
        prob, of = problem(seq, run.params)
        out = smooth(prob)
        seconds = time.perf_counter() - t0
        other = smooth(prob, _truth_start(run, k, prob, {k: of}))
        rows.append({**_judged(run, k, out, {k: of}), "seconds": seconds,
                     "truth_start_lower": float(_lower(other, out))})
        answers[k] = (out, of)
    return rows, answers


def _lower(a: Smoothed, b: Smoothed) -> bool:
    """Whether answer a is more probable than b (by more than ``SAME_COST``)."""
    return a.cost_per_dof < (1 - SAME_COST) * b.cost_per_dof


def group(run: Run, answers: dict[int, tuple[Smoothed, np.ndarray]]) -> dict[str, float]:
    """Every robot's data and detections as one problem, smoothed from the robots' own
    answers placed by their detections (``group_start``); and from the truth, to see
    whether that finds a more probable answer."""
    t0 = time.perf_counter()
    prob, pose_of = joint_problem(run.data, run.params, run.det_sigma)
    anchor = min(run.data)
    out = smooth(prob, group_start(run.data, prob, pose_of, answers))
    seconds = time.perf_counter() - t0
    other = smooth(prob, _truth_start(run, anchor, prob, pose_of))
    return {**_judged(run, anchor, out, pose_of), "seconds": seconds,
            "truth_start_lower": float(_lower(other, out))}


def fastslam(scenario_name: str, seed: int, method: str, particles: int
             ) -> list[dict[str, float]]:
    """FastSLAM (known association) on the same seed: each robot's final figures."""
    sc = load_scenario(scenario_name).with_overrides(
        seed=seed, association="known", method=method, particles=particles, iterations=20)
    with tempfile.TemporaryDirectory() as tmp:
        summary = simulate(sc, Path(tmp) / "run")
    return [{"map_error": r["map_error_m"], "aligned": r["map_error_aligned_m"],
             "ate": r["ate_rmse_m"]} for _, r in sorted(summary["robots"].items())]


def _mean_row(rows: list[dict[str, float]]) -> dict[str, float]:
    """The robots' figures averaged: a group's robots share one map, so one row."""
    return {key: float(np.mean([r[key] for r in rows])) for key in rows[0]}


def _seeds(text: str) -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: {err}") from None


def _cell(values: list[float]) -> str:
    mean, half, n = interval(values)
    if n == 0:
        return "-"
    return f"{mean:.2f} ± {half:.2f}" if n > 1 else f"{mean:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1-10", type=_seeds, help="seeds, e.g. 1-10 or 1,3,5")
    ap.add_argument("--particles", type=int, default=25, help="FastSLAM's particles")
    ap.add_argument("--scenario", default="paper")
    args = ap.parse_args()
    try:
        load_scenario(args.scenario).with_overrides(particles=args.particles)
    except ScenarioError as err:
        ap.exit(2, f"floor.py: {err}\n")
    rows: dict[str, list[dict[str, float]]] = {"single": [], "alone": [], "posterior": [],
                                               "group": []}
    for seed in args.seeds:
        run = simulated(args.scenario, seed)
        solo, answers = alone(run)
        new = {"single": fastslam(args.scenario, seed, "single", args.particles),
               "alone": solo,
               "posterior": [_mean_row(fastslam(args.scenario, seed, "posterior",
                                                args.particles))],
               "group": [group(run, answers)]}
        for key, found in new.items():
            rows[key] += found
        print(f"seed {seed}: map error, alone: smoother "
              + " ".join(f"{r['map_error']:.2f}" for r in new["alone"])
              + ", FastSLAM " + " ".join(f"{r['map_error']:.2f}" for r in new["single"])
              + f"; group: smoother {new['group'][0]['map_error']:.2f} "
              f"(by id {new['group'][0]['by_id']:.2f}), posterior "
              f"{new['posterior'][0]['map_error']:.2f}",
              file=sys.stderr, flush=True)
    seeds = (f"{args.seeds[0]}-{args.seeds[-1]}"
             if args.seeds == list(range(args.seeds[0], args.seeds[-1] + 1))
             else ",".join(map(str, args.seeds)))
    print(f"\n{args.scenario}, known association, seeds {seeds}: mean ± 95% interval "
          "over the robots' runs (alone) or the seeds (the group)")
    columns = ("map_error", "aligned", "ate", "by_id", "aligned_by_id")
    print(f"{'':44s} " + " ".join(f"{c:>14s}" for c in
                                  ("map error (m)", "aligned (m)", "ATE (m)", "by id (m)",
                                   "aligned by id")))
    for name, key in ((f"each robot alone: FastSLAM 1.0 ({args.particles} p)", "single"),
                      ("each robot alone: batch smoother", "alone"),
                      (f"the group: posterior, 20 it. ({args.particles} p)", "posterior"),
                      ("the group: batch smoother", "group")):
        print(f"{name:44s} " + " ".join(
            f"{_cell([r[m] for r in rows[key] if m in r]):>14s}" for m in columns))
    solo = rows["alone"]
    print(f"smoother: cost per degree of freedom, median alone "
          f"{statistics.median(r['cost_per_dof'] for r in solo):.3f}, group "
          f"{statistics.median(r['cost_per_dof'] for r in rows['group']):.3f}; "
          f"{statistics.median(r['seconds'] for r in solo):.1f} s per robot alone, "
          f"{statistics.median(r['seconds'] for r in rows['group']):.1f} s per group; "
          f"a start at the truth found a more probable answer in "
          f"{sum(r['truth_start_lower'] for r in solo):.0f} of {len(solo)} runs alone, "
          f"{sum(r['truth_start_lower'] for r in rows['group']):.0f} of "
          f"{len(rows['group'])} groups")


if __name__ == "__main__":
    main()
