"""`cslam report` and the comparison figures: PNGs that read back, report.md naming
them, overlays of several runs, drop periods, and one-line errors for bad input."""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from cslam.cli import launch
from cslam.plots import new_figure, plot_modes, shade_drops, write_compare_figures
from cslam.report import ReportError, add_report_parser, default_out, write_report
from cslam.results import Period, drop_periods, load_run
from cslam.sim import simulate
from tests.factories import scenario_text
from world.scenario import parse_scenario

PNG = b"\x89PNG\r\n\x1a\n"
DROP = "[[drops]]\nlink = [1, 2]\nstart = 1.0\nend = 2.0"  # timesteps 5-9


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A posterior run with a scheduled drop of link 1-2, and a single-robot run."""
    root = tmp_path_factory.mktemp("runs")
    out = []
    for name, method, extra in (("posterior", "posterior", DROP), ("single", "single", "")):
        sc = parse_scenario(scenario_text(robots=2, steps=20, method=method, extra=extra),
                            f"{name}.toml")
        simulate(sc, root / name)
        out.append(root / name)
    return out[0], out[1]


def assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == PNG
    image = matplotlib.image.imread(path)
    height, width = image.shape[:2]
    assert 150 <= height <= 2000 and 500 <= width <= 2000


def figure_links(md: Path) -> list[Path]:
    """The images report.md embeds, resolved against its folder."""
    return [md.parent / link for link in re.findall(r"!\[[^]]*\]\(([^)]+)\)", md.read_text())]


def table_rows(md: Path, which: int = 0) -> list[list[str]]:
    """The rows (after the header) of a table of report.md's Summary section: the
    summary table (0) or the frame-fair one (1)."""
    text = md.read_text().split("## Summary", 1)[1].split("\n## ", 1)[0]
    tables = [t for t in text.split("\n\n") if t.startswith("|")]
    if which >= len(tables):
        return []
    lines = tables[which].splitlines()[2:]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def shown(v: float | None, digits: int) -> str:
    """A figure as report.md's tables show it."""
    return "-" if v is None else f"{v:.{digits}f}"


def test_report_of_one_run_writes_pngs_and_a_report_that_names_them(
        runs: tuple[Path, Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(runs[0], run)
    md = write_report([run], default_out([run]))
    assert md == run / "report.md"
    figures = figure_links(md)
    assert sorted(p.name for p in figures) == sorted(
        ["map_error.png", "coverage.png", "pose_error.png", "processing_time.png",
         "communication.png", "modes.png"])
    for path in figures:
        assert path.parent == run / "figures"
        assert_png(path)
    summary = json.loads((run / "summary.json").read_text())
    rows = table_rows(md)
    assert [r[0] for r in rows] == ["1", "2", "mean / total"]
    r1 = summary["robots"]["1"]
    assert rows[0][1:5] == [f"{r1['map_error_m']:.3f}", f"{r1['map_error_aligned_m']:.3f}",
                            f"{r1['ate_rmse_m']:.3f}", str(r1["coverage"])]
    assert "1–2 at timesteps 5–9" in md.read_text()
    fair = table_rows(md, 1)
    assert [r[0] for r in fair] == ["1", "2", "mean"]
    for row, k in zip(fair, ("1", "2"), strict=False):
        r = summary["robots"][k]
        assert row[1:] == [shown(r["ate_aligned_m"], 3), shown(r["ate_aligned_run_m"], 3),
                           shown(r["rpe_trans_1s_m"], 3), shown(r["rpe_rot_1s_deg"], 2),
                           "-", "-", str(r["spurious"]),  # 4 s of run: no 10 s pair
                           shown(r["nees_pose"], 1), shown(r["nees_pose_in95"], 2),
                           shown(r["nees_landmarks"], 1), shown(r["nees_landmarks_in95"], 2)]
        assert row[2] != "-" and row[8] != "-"
    assert fair[2][2] == shown(summary["totals"]["ate_aligned_run_m"], 3)


def test_overlay_of_two_runs_has_a_row_per_run(runs: tuple[Path, Path],
                                               tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    md = write_report(list(runs), out)
    assert md == out / "report.md"
    assert [r[0] for r in table_rows(md)] == ["posterior-5 seed 1", "single seed 1"]
    fair = table_rows(md, 1)
    assert [r[0] for r in fair] == ["posterior-5 seed 1", "single seed 1"]
    single = json.loads((runs[1] / "summary.json").read_text())["totals"]
    assert fair[1][1] == shown(single["ate_aligned_m"], 3)
    assert fair[1][7] == shown(single["spurious"], 1)
    folders = re.findall(r"\| `([^`]+)` \|", md.read_text())
    assert [(md.parent / f).resolve() for f in folders] == [r.resolve() for r in runs]
    for path in figure_links(md):
        assert path.parent == out / "figures"
        assert_png(path)
    assert default_out(list(runs)) == runs[0].parent / "report"


def runs_rows(md: Path) -> list[list[str]]:
    """The rows of report.md's table of runs (after its header)."""
    text = md.read_text().split("## Summary", 1)[0]
    lines = [line for line in text.splitlines() if line.startswith("|")][2:]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def test_the_table_of_runs_names_each_runs_scenario_and_association(
        runs: tuple[Path, Path], tmp_path: Path) -> None:
    known = tmp_path / "known"
    simulate(parse_scenario(scenario_text(robots=1, steps=5, method="single",
                                          association="known"), "k.toml"), known)
    md = write_report([runs[1], known], tmp_path / "out")
    assert [[r[0], *r[2:5]] for r in runs_rows(md)] == [
        ["single seed 1 (single)", "small", "unknown", "single"],
        ["single seed 1 (known)", "small", "known", "single"]]


def test_same_method_twice_is_told_apart_by_folder(runs: tuple[Path, Path],
                                                   tmp_path: Path) -> None:
    md = write_report([runs[1], runs[1]], tmp_path / "twice")
    assert [r[0] for r in table_rows(md)] == ["single seed 1 (single)"] * 2


def test_unfinished_run_is_reported_from_its_metrics(runs: tuple[Path, Path],
                                                     tmp_path: Path) -> None:
    run = tmp_path / "died"
    shutil.copytree(runs[0], run)
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").unlink()
    loaded = load_run(run)
    assert not loaded.finished
    for k, got in loaded.robot_summary().items():
        want = summary["robots"][k]
        for key in ("map_error_m", "ate_rmse_m", "compute_ms_median", "wait_ms_median"):
            assert got[key] == pytest.approx(want[key], rel=1e-6), key
        for key in ("coverage", "full_coverage_step", "bytes_sent", "bytes_recv"):
            assert got[key] == want[key], key
    md = write_report([run], run)
    assert "did not finish" in md.read_text()
    assert "aligned map error (m)" not in md.read_text()  # no such column
    assert table_rows(md, 1) == []  # nor frame-fair figures


def test_drop_periods_pair_drops_with_restores_and_merge_the_scenario_drops() -> None:
    events = [
        {"kind": "join", "timestep": 1, "robots": [1, 2]},
        {"kind": "drop", "timestep": 5, "time": 1.0, "robots": [1, 2]},
        {"kind": "drop", "timestep": 6, "time": 1.2, "robots": [2, 1]},  # already cut
        {"kind": "restore", "timestep": 9, "time": 1.8, "robots": [2, 1]},
        {"kind": "drop", "timestep": None, "time": 2.4, "robots": [3]},  # never restored
        {"kind": "restore", "timestep": 14, "robots": [2, 3]},  # nothing to restore
    ]
    scheduled = [{"link": [1, 2], "start": 1.6, "end": 2.4},
                 {"link": [2, 3], "start": 0.0, "end": 0.4}]
    assert drop_periods(events, scheduled, 0.2, end=20) == [
        Period((2, 3), 0, 2), Period((1, 2), 5, 12), Period((3,), 12, 20)]
    assert [p.label for p in drop_periods(events, [], 0.2, 20)] == ["1–2", "3 isolated"]


def test_shade_drops_marks_each_period_and_names_its_link() -> None:
    ax = new_figure(1, 1)[1][0, 0]
    shade_drops(ax, [Period((1, 2), 5, 9), Period((3,), 12, 20)])
    spans = [p.get_x() for p in ax.patches], [p.get_width() for p in ax.patches]
    assert spans == ([4.5, 11.5], [4.0, 8.0])
    assert [t.get_text().strip() for t in ax.texts] == ["1–2", "3 isolated"]
    assert ax.get_legend_handles_labels()[1] == ["link drop"]


def test_plot_modes_draws_a_bar_per_multi_robot_stretch() -> None:
    ax = new_figure(1, 1)[1][0, 0]
    t = np.arange(10)
    multi = np.array([0, 1, 1, 0, 0, 1, 1, 1, 0, 1], bool)
    plot_modes(ax, {"robot 1": (t, multi), "robot 2": (t, ~multi)}, ["C0", "C1"])
    one, two = ([(float(p.vertices[:, 0].min()), float(p.vertices[:, 0].max()))
                 for p in c.get_paths()] for c in ax.collections)
    assert one == [(0.5, 2.5), (4.5, 7.5), (8.5, 9.5)]
    assert two == [(-0.5, 0.5), (2.5, 4.5), (7.5, 8.5)]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["robot 1", "robot 2"]


def test_report_figures_do_not_touch_pyplot(runs: tuple[Path, Path], tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    write_report([runs[1]], tmp_path / "r")
    assert plt.get_fignums() == before


HEADER = ("timestep,time,robot,method,mode,neighbours,map_error,map_rmse,pose_error,coverage,"
          "iterations,compute_ms,wait_ms,bytes_sent,bytes_recv,msgs_sent,msgs_recv,spurious,"
          "frame\n")


def folder_with(metrics: bytes | None) -> object:
    """A maker of a folder holding ``metrics`` as metrics.csv (none if None)."""
    def make(root: Path) -> Path:
        folder = root / "run"
        folder.mkdir()
        if metrics is not None:
            (folder / "metrics.csv").write_bytes(metrics)
        return folder
    return make


def a_file(root: Path) -> Path:
    (root / "file.txt").write_text("x")
    return root / "file.txt"


@pytest.mark.parametrize(("make", "message"), [
    (lambda root: root / "nowhere", "nowhere: no such folder"),
    (a_file, "file.txt: not a folder"),
    (folder_with(None), "run: not a results folder (no metrics.csv)"),
    (folder_with(b"timestep,robot\n0,1\n"),
     "metrics.csv: not a metrics file (no column 'method')"),
    (folder_with(HEADER.encode() + b"0,0,1,single,single,,x,1,1,3,0,1,0,0,0,0,0,0,1\n"),
     "metrics.csv: line 2: map_error is not a number: 'x'"),
    (folder_with(HEADER.encode() + b"0.5,0,1,single,single,,1,1,1,3,0,1,0,0,0,0,0,0,1\n"),
     "metrics.csv: line 2: timestep is not an integer: '0.5'"),
    (folder_with(HEADER.encode() + b"0,0,1,single\n"), "metrics.csv: line 2: too few cells"),
    (folder_with(HEADER.encode()), "metrics.csv: no rows"),
    (folder_with(b"\xff\xfe\x00\x01garbage"), "metrics.csv: cannot read"),
])
def test_bad_input_is_one_clear_error(tmp_path: Path, make: object, message: str) -> None:
    folder = make(tmp_path)  # type: ignore[operator]
    with pytest.raises(ReportError, match=re.escape(message)) as err:
        write_report([folder], tmp_path / "out")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_unreadable_summary_and_events_name_the_file(runs: tuple[Path, Path],
                                                     tmp_path: Path) -> None:
    run = tmp_path / "broken"
    shutil.copytree(runs[1], run)
    (run / "events.jsonl").write_text('{"kind": "join"}\n{not json\n')
    with pytest.raises(ReportError, match=r"events\.jsonl: cannot read"):
        write_report([run], run)
    (run / "events.jsonl").write_text('{"kind": "drop", "timestep": 3, "robots": ["x"]}\n')
    with pytest.raises(ReportError, match=r"a drop in events\.jsonl or scenario\.toml is "
                       "malformed"):
        write_report([run], run)
    (run / "events.jsonl").write_text("")
    (run / "summary.json").write_text("[1, 2]")
    with pytest.raises(ReportError, match=r"summary\.json: not a run summary"):
        write_report([run], run)


def test_report_subcommand_exits_2_with_one_line(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="cslam")
    add_report_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["report", str(tmp_path / "missing")])
    assert launch(args.func, args) == 2
    err = capsys.readouterr().err
    assert err == f"cslam: error: {tmp_path / 'missing'}: no such folder\n"


def test_report_subcommand_writes_the_report(runs: tuple[Path, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="cslam")
    add_report_parser(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "rep"
    args = parser.parse_args(["report", str(runs[0]), str(runs[1]), "--out", str(out)])
    assert launch(args.func, args) == 0
    assert capsys.readouterr().out == f"report in {out / 'report.md'}\n"
    assert (out / "figures" / "map_error.png").exists()


def _row(method: str, iterations: int | str, value: float, half: float) -> dict:
    row: dict = {"method": method, "iterations": iterations, "seeds": 3}
    for name, v, h in (("map_error_m", value, half), ("bytes_per_step", value * 1e5, half),
                       ("full_coverage_step", math.nan, math.nan)):
        row[name], row[f"{name}_ci95"], row[f"{name}_n"] = v, h, 0 if math.isnan(v) else 3
    return row


def test_compare_figures_one_png_per_figure_with_values(tmp_path: Path) -> None:
    rows = [_row("single", "", 1.3, 0.1), _row("no-consensus", "", 1.1, math.nan)]
    rows += [_row(m, it, base - it / 100, 0.05) for m, base in (("weight", 1.0),
                                                                 ("posterior", 0.9))
             for it in (5, 10, 20)]
    paths = write_compare_figures(rows, tmp_path / "cmp")
    assert [p.name for p in paths] == ["compare_map_error_m.png", "compare_bytes_per_step.png"]
    for p in paths:
        assert_png(p)
    assert not (tmp_path / "cmp" / "compare_full_coverage_step.png").exists()


def test_compare_md_has_a_table_of_the_frame_fair_figures(runs: tuple[Path, Path],
                                                           tmp_path: Path) -> None:
    from cslam.compare import FAIR_FIGURES, Cell, table, write_table

    post, single = (json.loads((r / "summary.json").read_text()) for r in runs)
    results = {Cell("posterior", 5, 1): post, Cell("posterior", 5, 2): post,
               Cell("single", 5, 1): single}
    rows = table(results)
    assert rows[1]["method"] == "posterior" and rows[1]["seeds"] == 2
    for name in FAIR_FIGURES:
        vals = [r[name] for r in post["robots"].values() if r[name] is not None]
        assert rows[1][name] == pytest.approx(np.mean(vals) if vals else math.nan,
                                              nan_ok=True), name
    _, md = write_table(rows, tmp_path)
    tables = [t.splitlines() for t in md.read_text().split("\n\n") if t.startswith("|")]
    assert len(tables) == 2
    assert tables[1][0] == "| method | iterations | seeds | " + " | ".join(FAIR_FIGURES) + " |"
    cells = [c.strip() for c in tables[1][2].strip("|").split("|")]
    assert cells[:4] == ["single", "", "1", f"{single['totals']['ate_aligned_m']:.2f}"]
    assert not set(FAIR_FIGURES) & set(tables[0][0].split(" | "))


def test_compare_figures_of_baselines_only(tmp_path: Path) -> None:
    paths = write_compare_figures([_row("single", "", 1.3, 0.1)], tmp_path)
    assert len(paths) == 2
    assert write_compare_figures([], tmp_path) == []


@pytest.mark.parametrize(("command", "line"), [
    ("report", "cslam: interrupted\n"), ("bench", "cslam: interrupted\n"),
    ("sim", "cslam: interrupted; finished timesteps are written\n")])
def test_ctrl_c_says_what_was_kept_only_where_timesteps_are_written(
        command: str, line: str, capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted(args: argparse.Namespace) -> int:
        raise KeyboardInterrupt

    assert launch(interrupted, argparse.Namespace(command=command)) == 130
    assert capsys.readouterr().err == line
