"""``sdec-trl benchmark``: the grid, Ray runs, restarts, failures and the outputs."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from sdec_trl.benchmark import METHODS, SCALES, Trial, build_grid, run, run_trial
from sdec_trl.cli import main

pytest.importorskip("ray")


def test_the_scales_cover_every_method_and_setting():
    for scale in SCALES:
        trials = build_grid(scale)
        names = [t.name for t in trials]
        assert len(names) == len(set(names))  # one folder per trial
        assert {t.method for t in trials} == set(METHODS)
        assert {t.system for t in trials if t.method == "dp"} == {"pendulum"}  # 2-D state only
        assert all(t.seed == 0 for t in trials if not t.trained)
    quick = build_grid("quick")
    assert {t.system for t in quick} == {"pendulum", "pendubot", "quadrotor2d", "cartpole"}
    assert {t.sigma for t in quick if "noise" in t.studies} == {0.0, 1.0, 2.0, 3.0}
    paper = build_grid("paper", studies=["table"])
    drone = next(t for t in paper if t.system == "quadrotor2d" and t.method == "sdec-rff")
    assert (
        dict(drone.settings)["num_features"] == 4096
        and dict(drone.settings)["total_steps"] == 200_000
    )
    assert {t.seed for t in paper if t.trained} == {0, 1, 2, 3}


def test_axes_narrow_and_settings_override():
    trials = build_grid(
        "smoke",
        methods=["sdec-rff", "lqr"],
        sigmas=[1.0],
        studies=["table"],
        overrides={"*": {"batch_size": 32}, "lqr": {"action_cost": 0.5}},
    )
    assert sorted((t.method, t.sigma) for t in trials) == [("lqr", 1.0), ("sdec-rff", 1.0)]
    rff = next(t for t in trials if t.method == "sdec-rff")
    lqr = next(t for t in trials if t.method == "lqr")
    assert dict(rff.settings)["batch_size"] == 32 and "batch_size" not in dict(lqr.settings)
    assert dict(lqr.settings) == {"action_cost": 0.5}
    with pytest.raises(ValueError, match="unknown method"):
        build_grid("smoke", methods=["ppo"])
    with pytest.raises(ValueError, match="unknown scale"):
        build_grid("huge")
    # a sweep point shared with the table is one trial, in both studies
    smoke = build_grid("smoke", methods=["sdec-rff"])
    shared = [t for t in smoke if {"table", "features"} <= t.studies]
    assert len(shared) == 1 and dict(shared[0].settings)["num_features"] == 64


def test_a_partial_trained_trial_resumes_from_its_checkpoint(tmp_path):
    from sdec_trl.training import SACTrainer
    from sdec_trl.training.recipes import make_config

    (trial,) = [t for t in build_grid("smoke", methods=["sdec-rff"], sigmas=[0], studies=["table"])]
    settings = {"features": "rff", **trial.options(), "total_steps": 600}
    config = make_config(
        "sac",
        system="pendulum",
        sigma=0.0,
        seed=0,
        threads=1,
        eval_episodes=trial.eval_episodes,
        **settings,
    )
    folder = tmp_path / "runs" / trial.name
    SACTrainer(config, folder, progress=False).train()  # "killed" after 600 of 1200 steps
    record = run_trial(trial, tmp_path)
    assert record["status"] == "done" and record["frames"] == 1200
    logged = [
        int(r["frames"])
        for r in _rows(folder / "logs" / "scalars" / "eval" / "return_mean.csv", ("frames", "mean"))
    ]
    assert logged == [600, 1200]  # the first half was kept, not trained again
    assert json.loads((folder / "trial.json").read_text())["frames"] == 1200
    again = run_trial(trial, tmp_path)
    assert again["skipped"] and again["final_mean"] == record["final_mean"]


def test_the_restarts_of_a_trial_train_side_by_side_and_are_read_back(tmp_path):
    from sdec_trl.benchmark import run_benchmark
    from sdec_trl.benchmark.runner import trial_config, trial_restarts
    from sdec_trl.training.restarts import RestartsTrainer

    over = {"*": {"restarts": 2, "validation_seed": 5, "total_steps": 600, "eval_every": 300}}
    (trial,) = build_grid(
        "smoke", methods=["sdec-rff"], sigmas=[0], studies=["table"], overrides=over
    )
    assert trial_restarts(trial) == 2
    assert trial_restarts(next(t for t in build_grid("smoke") if not t.trained)) == 1
    lines = []
    (record,) = run_benchmark([trial], tmp_path, workers=2, progress=False, echo=lines.append)
    assert record["status"] == "done" and record["frames"] == 2 * 600, record
    # one task per restart, then the trial's own, which read them back (nothing trained twice)
    assert sum(" restart " in line for line in lines) == 2 and len(lines) == 3, lines
    folder = tmp_path / "runs" / trial.name
    for j in (0, 1):
        logged = _rows(
            folder / f"restart_{j}" / "logs" / "scalars" / "eval" / "return_mean.csv",
            ("frames", "mean"),
        )
        assert len(logged) == 2 and int(logged[-1]["frames"]) == 600  # each trained once
    side_by_side = list(csv.DictReader(io.StringIO((folder / "restarts.csv").read_text())))
    # the same runs and the same choice as one process training them one after another
    summary = RestartsTrainer(trial_config(trial), tmp_path / "one_process", progress=False).train()
    for row, alone in zip(side_by_side, summary["restarts"], strict=True):
        assert int(row["seed"]) == alone["seed"]
        assert float(row["validation_mean"]) == pytest.approx(alone["validation_mean"], abs=1e-9)
        assert (row["deployed"] == "True") == alone["deployed"]
    assert record["selected_mean"] == pytest.approx(summary["best"]["mean"], abs=1e-9)


def test_a_failing_restart_fails_its_trial_and_the_other_restarts_finish(tmp_path):
    from sdec_trl.benchmark import run_benchmark

    over = {"*": {"restarts": 2, "validation_seed": 5, "total_steps": 600, "eval_every": 600}}
    (trial,) = build_grid(
        "smoke", methods=["sdec-rff"], sigmas=[0], studies=["table"], overrides=over
    )
    # restart 1's folder holds a run of other settings, which no restart may resume
    foreign = tmp_path / "runs" / trial.name / "restart_1"
    foreign.mkdir(parents=True)
    (foreign / "config.json").write_text("{}")
    lines = []
    (record,) = run_benchmark([trial], tmp_path, workers=2, progress=False, echo=lines.append)
    assert record["status"] == "failed" and "restart" not in record
    assert record["error"].startswith("restart 1: ValueError: the checkpoint in "), record
    assert "comes from another configuration" in record["error"], record
    assert any(line.startswith("FAILED") and "restart 1" in line for line in lines), lines
    # restart 0 trained all the same (a later benchmark keeps it), no choice was written
    folder = tmp_path / "runs" / trial.name
    assert (folder / "restart_0" / "best.pt").exists()
    assert not (folder / "trial.json").exists() and not (folder / "restarts.csv").exists()
    assert (foreign / "config.json").read_text() == "{}"


def _rows(path, names):
    return [dict(zip(names, row)) for row in csv.reader(io.StringIO(path.read_text()))]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    result = run(out, "smoke", workers=2, progress=False, echo=lambda *_: None)
    return out, result


def test_smoke_end_to_end_on_two_ray_workers(smoke):
    out, result = smoke
    assert not result["failed"]
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert len(rows) == len(result["trials"]) == len(build_grid("smoke")) == 27
    assert all(r["status"] == "done" and r["final_mean"] for r in rows)
    table = (out / "table.md").read_text()
    body = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(body) == len(METHODS)  # every method has its row
    for line in body:  # and every cell is filled
        cells = line.strip("| ").split(" | ")[1:]
        assert len(cells) == 2 and all(c and "n/a" not in c and "failed" not in c for c in cells)
    assert "(paper: -279 +- 175)" in table  # the paper's number beside SDEC's cell
    names = sorted(p.name for p in result["figures"])
    assert names == [
        "alpha.png",
        "curves_pendulum_sigma0.png",
        "curves_pendulum_sigma1.png",
        "features.png",
        "noise.png",
        "trajectories_pendulum.png",
    ]
    assert all(p.stat().st_size > 10_000 for p in result["figures"])
    # the dynamic-programming optimum is the best cell of each pendulum column
    dp = {r["sigma"]: float(r["final_mean"]) for r in rows if r["method"] == "dp"}
    assert all(float(r["final_mean"]) <= dp[r["sigma"]] + 1e-9 for r in rows if r["sigma"] in dp)
    # every trial is an ordinary run folder: a trained one can be evaluated on its own
    dkuc = next(r for r in rows if r["method"] == "dkuc")
    assert main(["eval", dkuc["run_dir"], "--episodes", "2"]) == 0


def test_a_restarted_benchmark_skips_what_it_finished(smoke):
    out, first = smoke
    t0 = time.perf_counter()
    again = run(out, "smoke", progress=False, echo=lambda *_: None)
    assert all(r["skipped"] for r in again["records"])
    assert [r["final_mean"] for r in again["records"]] == [
        r["final_mean"] for r in first["records"]
    ]
    assert time.perf_counter() - t0 < 30  # no trial ran again


def test_a_failing_trial_is_reported_and_the_others_finish(tmp_path, capsys):
    argv = [
        "benchmark",
        "--scale",
        "smoke",
        "--out",
        str(tmp_path),
        "--methods",
        "lqr",
        "energy",
        "--studies",
        "table",
        "--sigmas",
        "0",
        "--set",
        "energy.bogus=1",
        "--workers",
        "2",
        "--no-progress",
        "--no-figures",
    ]
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "FAILED pendulum sigma=0 energy seed=0: ValueError: unknown option(s) ['bogus']" in out
    assert "1 of 2 trials done, 1 failed" in out
    rows = {
        r["method"]: r for r in csv.DictReader(io.StringIO((tmp_path / "results.csv").read_text()))
    }
    assert rows["lqr"]["status"] == "done" and rows["energy"]["status"] == "failed"
    assert "unknown option" in rows["energy"]["error"]
    assert "| Energy-based | failed" in (tmp_path / "table.md").read_text()


def test_a_killed_benchmark_started_again_skips_finished_trials(tmp_path):
    argv = [
        sys.executable,
        "-m",
        "sdec_trl.cli",
        "benchmark",
        "--scale",
        "smoke",
        "--out",
        str(tmp_path),
        "--methods",
        "lqr",
        "energy",
        "dp",
        "cem-mpc",
        "--studies",
        "table",
        "--workers",
        "1",
        "--no-progress",
        "--no-figures",
    ]
    log = open(tmp_path / "first_attempt.log", "w")
    proc = subprocess.Popen(
        argv,
        start_new_session=True,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    deadline = time.time() + 120
    markers = []
    while time.time() < deadline and not markers:
        markers = list(tmp_path.glob("runs/*/trial.json"))
        time.sleep(0.5)
    assert markers, (
        "no trial finished in time: " + (tmp_path / "first_attempt.log").read_text()[-2000:]
    )
    os.killpg(proc.pid, signal.SIGTERM)
    # The driver stops its trials before it exits (Ray's workers are in process groups of
    # their own, so nothing else would): after this no worker writes a run folder.
    assert proc.wait(timeout=60) in (130, 143)
    log.close()
    assert "its trials were stopped too" in (tmp_path / "first_attempt.log").read_text()
    finished = {p.parent.name: p.stat().st_mtime_ns for p in tmp_path.glob("runs/*/trial.json")}
    assert 1 <= len(finished) < 8
    result = run(
        tmp_path,
        "smoke",
        methods=["lqr", "energy", "dp", "cem-mpc"],
        studies=["table"],
        workers=2,
        figures=False,
        progress=False,
        echo=lambda *_: None,
    )
    assert not result["failed"] and len(result["records"]) == 8
    for name, mtime in finished.items():  # what had finished was not run again
        assert (tmp_path / "runs" / name / "trial.json").stat().st_mtime_ns == mtime
    assert sum(r["skipped"] for r in result["records"]) == len(finished)


def test_without_ray_the_command_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["benchmark", "--out", str(tmp_path)]) == 2
    assert 'pip install "sdec-trl[benchmark]"' in capsys.readouterr().err


def test_bad_overrides_are_refused(tmp_path, capsys):
    assert main(["benchmark", "--out", str(tmp_path), "--set", "nope"]) == 2
    assert "[METHOD.]KEY=VALUE" in capsys.readouterr().err
    assert main(["benchmark", "--out", str(tmp_path), "--set", "ppo.lr=1"]) == 2
    assert "unknown method 'ppo'" in capsys.readouterr().err


def test_override_values_take_json_and_python_spellings():
    from sdec_trl.cli import _parse_overrides

    got = _parse_overrides(
        ["symmetry=True", "sdec-rff.value_prior=false", "validation_seed=None", "lr=3e-4",
         "bandwidth_scales=[1, 2]", "failure_region=near"]
    )  # fmt: skip
    assert got == {
        "*": {"symmetry": True, "validation_seed": None, "lr": 3e-4, "bandwidth_scales": (1, 2),
              "failure_region": "near"},
        "sdec-rff": {"value_prior": False},
    }  # fmt: skip
    assert got["*"]["symmetry"] is True  # a bool, not the truthy string "True"


def test_parse_value_reads_literals_and_runs_no_code():
    from sdec_trl.training.config import parse_value

    assert parse_value("'lstsq'") == "lstsq" and parse_value("lstsq") == "lstsq"
    assert parse_value("(1, 2)") == (1, 2) and parse_value("[0.5, 1]") == (0.5, 1)
    assert parse_value("False") is False and parse_value("false") is False
    assert parse_value("None") is None and parse_value("2048") == 2048
    # the benchmark scripts read --set with eval() before: a call is now only text
    assert parse_value("__import__('os').getcwd()") == "__import__('os').getcwd()"


def test_parse_assignments_split_at_the_first_equals_and_name_the_flag():
    from sdec_trl.training.config import parse_assignment, parse_assignments

    assert parse_assignment("landmark_low=[0, 1]") == ("landmark_low", (0, 1))
    assert parse_assignments(["a=1", "b=x=y", "c=True"]) == {"a": 1, "b": "x=y", "c": True}
    for bad in ("noequals", "=3", " =3"):
        with pytest.raises(ValueError, match=r"--variant expects NAME=V, got"):
            parse_assignment(bad, flag="--variant", form="NAME=V")
    with pytest.raises(ValueError, match=r"unknown key 'zz'; expected one of \['a', 'b'\]"):
        parse_assignments(["a=1", "zz=2"], fields=("b", "a"))
    # the benchmark scripts split with str.split before: a malformed item was an unpacking error
    with pytest.raises(ValueError, match="--set expects KEY=VALUE, got 'num_features'"):
        parse_assignments(["num_features"])


def test_trial_names_are_readable_and_distinct():
    a = Trial("pendulum", 1.0, "lqr")
    b = Trial("pendulum", 1.0, "lqr", settings=(("action_cost", 0.5),))
    assert a.name == "pendulum_sigma1_lqr_seed0" and b.name.startswith(a.name + "_")
    assert a != b and a == Trial("pendulum", 1.0, "lqr", studies=frozenset({"noise"}))


def test_report_only_writes_the_outputs_of_what_finished(tmp_path, capsys):
    common = ["--scale", "smoke", "--out", str(tmp_path), "--studies", "table", "--sigmas", "0"]
    common += ["--no-progress", "--no-figures"]
    assert main(["benchmark", *common, "--methods", "lqr", "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["benchmark", *common, "--methods", "lqr", "energy", "--report-only"]) == 0
    out = capsys.readouterr().out
    assert "pending pendulum sigma=0 energy seed=0" in out and "1 of 2 trials done, 0 failed" in out
    assert not list(tmp_path.glob("runs/*energy*/trial.json"))  # nothing ran
    table = (tmp_path / "table.md").read_text()
    assert "| Energy-based | pending" in table and "| LQR | -1101.1" in table


def test_the_alpha_sweep_runs_at_bandwidth_1_whatever_the_recipe():
    # the pendulum's random-feature recipe has bandwidth 0.5, at which alpha = 0.5 diverges;
    # the sweep pins 1 there (its alpha = 0 point included) and keeps the recipe's otherwise
    alpha = [t for t in build_grid("smoke") if "alpha" in t.studies]
    rff = [dict(t.settings) for t in alpha if t.method == "sdec-rff"]
    assert len(rff) == 2 and all(s["bandwidth"] == 1.0 for s in rff)
    assert all("bandwidth" not in dict(t.settings) for t in alpha if t.method == "sdec-nystrom")


def test_a_cell_of_validated_runs_reports_the_chosen_checkpoints():
    from sdec_trl.benchmark.report import _cell

    def record(final, selected):
        std = {"final_std": 1.0, "selected_std": None if selected is None else 2.0}
        return {"status": "done", "final_mean": final, "selected_mean": selected, **std}

    assert _cell([record(-30.0, -10.0), record(-50.0, -20.0)]) == (
        "-15.0 +- 2.0 (chosen on validation starts)"
    )
    assert _cell([record(-30.0, None), record(-50.0, None)]) == "-40.0 +- 1.0"
