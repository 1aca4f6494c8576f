"""``safetraj sweep``: a tiny sweep on a local Ray, a killed worker and ``--resume``, bad input,
no Ray, and ``safetraj plot`` over a sweep folder."""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torchrl.checkpoint import Checkpoint
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests.trainers.test_plots import make_run
from torchrl_safetraj.cli import main
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers import plots
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.run_dir import RunDir
from torchrl_safetraj.trainers.setup import read_variants_file
from torchrl_safetraj.trainers.sweep import (
    NO_RAY,
    SUMMARY_COLUMNS,
    open_runs,
    parse_seeds,
    plan_sweep,
    run_summary,
)

EXAMPLES = Path(__file__).parents[2] / "examples"

TINY_OPTIONS = dict(
    policy_steps=2, num_paths=4, horizon=15, num_centers=5, gp_max_iter=20, wandb="disabled"
)
TINY = [*(f"--{k.replace('_', '-')}={v}" for k, v in TINY_OPTIONS.items()), "--no-video"]
GRID = ["--safety", "penalty", "none", "--seeds", "0-1"]
RUNS = ["cartpole-none-seed0", "cartpole-none-seed1", "cartpole-penalty-seed0"]
RUNS = sorted([*RUNS, "cartpole-penalty-seed1"])


def safetraj(*args: str, **popen) -> subprocess.Popen:
    """``python -m torchrl_safetraj ARGS`` in a subprocess (the console script's code path)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    return subprocess.Popen(
        [sys.executable, "-m", "torchrl_safetraj", *args], text=True, env=env, **popen
    )


def finished(*args: str, timeout: float = 400) -> subprocess.CompletedProcess:
    process = safetraj(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout, stderr = process.communicate(timeout=timeout)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def read_summary(folder: Path) -> list[dict]:
    with open(folder / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


def checkpointed_buffer(run: RunDir) -> TensorDictReplayBuffer:
    config = run.read_config()
    size = (config.random_episodes + config.episodes) * get_task(config.task).horizon
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(size))  # as the run sizes it
    Checkpoint(replay_buffer=buffer).load(run.checkpoint_path, components=["replay_buffer"])
    return buffer


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """2 modes x 2 seeds, 1 episode each, on a local Ray (2 cores: two runs at a time)."""
    out = tmp_path_factory.mktemp("sweep")
    result = finished("sweep", *GRID, "--episodes", "1", *TINY, "--output-dir", str(out))
    assert result.returncode == 0, result.stderr
    return out, result


# -- the tiny sweep -------------------------------------------------------------------------
def test_each_run_is_a_train_run_folder(tiny_sweep):
    out, _ = tiny_sweep
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == RUNS
    for name in RUNS:
        run = RunDir.open(out / name)  # with a checkpoint
        config = run.read_config()
        assert config.run_name == name and config.output_dir == str(out)
        assert (config.episodes, config.policy_steps, config.threads) == (1, 2, 1)
        assert not config.progress  # the sweep's default: no per-run bars
        assert [row["episode"] for row in run.read_metrics()] == [-1, 0]
        assert run.plot_path.exists()


def test_one_line_per_run_and_the_summary(tiny_sweep):
    out, result = tiny_sweep
    lines = result.stdout.splitlines()
    assert lines[0] == f"sweep: 4 runs in {out}, 4 to run (0 finished before)"
    rows = read_summary(out)
    assert list(rows[0]) == list(SUMMARY_COLUMNS)
    assert [(r["experiment"], r["seed"]) for r in rows] == [
        ("cartpole-penalty", "0"),
        ("cartpole-penalty", "1"),
        ("cartpole-none", "0"),
        ("cartpole-none", "1"),
    ]
    for row in rows:
        run = RunDir(row["run_dir"])
        metrics = run.read_metrics()
        assert row["status"] == "finished" and row["error"] == ""
        assert row["episodes"] == "1"
        assert float(row["final_return"]) == metrics[-1]["return"]
        assert row["violating_episodes"] == str(int(metrics[-1]["violation"]))
        assert row["first_success"] == ("0" if metrics[-1]["success"] else "")
        assert float(row["wall_time_s"]) == metrics[-1]["wall_time_s"]
        head = f"{row['experiment']} seed {row['seed']}: return {metrics[-1]['return']:.3f}, "
        (line,) = [line for line in lines if line.startswith(head)]
        assert f"{row['violating_episodes']}/1 episodes violating" in line
        assert line.endswith(f"wall {metrics[-1]['wall_time_s']:.0f}s")
    assert lines[-3:] == [
        f"summary: {out / 'summary.csv'}",
        f"plot: {out / 'plots.png'}",
        f"plot: {out / 'summary.png'}",
    ]
    assert "sweep: 100%" in result.stderr  # the bar over runs


def test_sweep_figure_and_plot_of_the_sweep_folder(tiny_sweep, tmp_path, monkeypatch):
    out, _ = tiny_sweep
    assert (out / "plots.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    figures = []
    monkeypatch.setattr(plots.plt, "close", figures.append)  # keep the figure to inspect it
    assert main(["plot", str(out), "--output", str(tmp_path / "sweep.png")]) == 0
    (figure,) = figures
    labels = [line.get_label() for line in figure.axes[0].get_lines()]
    assert labels == ["cartpole-none (2 runs)", "cartpole-penalty (2 runs)"]
    bars = figure.axes[1].patches  # 2 modes x episodes -1 and 0
    runs = [RunDir(out / name) for name in RUNS]
    expected = [sum(r.read_metrics()[e]["violation"] for r in runs[:2]) for e in (0, 1)]
    expected += [sum(r.read_metrics()[e]["violation"] for r in runs[2:]) for e in (0, 1)]
    assert [bar.get_height() for bar in bars] == expected


def test_resume_of_a_finished_sweep_runs_nothing_unless_extended(tiny_sweep):
    out, _ = tiny_sweep
    options = {**TINY_OPTIONS, "video": False, "episodes": 1, "threads": 1}
    plan = plan_sweep(
        options, safety=["penalty", "none"], seeds=[0, 1], output_dir=str(out), resume=True
    )
    assert [item.action for item in plan] == ["done"] * 4
    assert [run_summary(item.config)["episodes"] for item in plan] == [1] * 4
    options["episodes"] = 2  # a larger --episodes extends every run
    plan = plan_sweep(
        options, safety=["penalty", "none"], seeds=[0, 1], output_dir=str(out), resume=True
    )
    assert [item.action for item in plan] == ["resume"] * 4


# -- a killed worker, then --resume ---------------------------------------------------------
def _worker_of(run_name: str) -> int | None:
    """PID of the Ray worker running ``run_name`` (its process title names the task)."""
    for entry in Path("/proc").iterdir():
        try:
            title = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue
        if title.startswith(f"ray::safetraj {run_name}"):
            return int(entry.name)
    return None


@pytest.mark.slow
def test_a_killed_worker_fails_one_run_and_resume_finishes_it_with_the_same_buffer(tmp_path):
    args = ["sweep", *GRID, "--episodes", "2", *TINY, "--output-dir", str(tmp_path)]
    process = safetraj(*args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    victim = RunDir(tmp_path / "cartpole-penalty-seed1")
    deadline, pid = time.monotonic() + 300, None
    while pid is None and time.monotonic() < deadline:  # mid-way: 2 of its 3 episodes in
        if victim.metrics_path.exists() and len(victim.read_metrics()) >= 2:
            pid = _worker_of("cartpole-penalty-seed1")
        time.sleep(0.05)
    assert pid is not None, "the run never reached its second episode"
    os.kill(pid, signal.SIGKILL)
    stdout, _ = process.communicate(timeout=400)
    assert process.returncode == 1, stdout
    # (Ray itself prints a "(raylet) A worker died ..." line too)
    (failed,) = [line for line in stdout.splitlines() if line.startswith("cartpole-penalty seed 1")]
    assert failed.startswith("cartpole-penalty seed 1: FAILED after ")
    assert "The worker died unexpectedly" in failed
    assert sum(line.endswith("s") and ": return " in line for line in stdout.splitlines()) == 3
    assert [r["status"] for r in read_summary(tmp_path)] == ["finished", "failed"] + [
        "finished"
    ] * 2
    killed_rows = victim.read_metrics()
    saved = checkpointed_buffer(victim)[:]
    assert 0 < len(saved) <= killed_rows[-1]["total_env_steps"]

    result = finished(*args, "--resume")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0] == f"sweep: 4 runs in {tmp_path}, 1 to run (3 finished before)"
    assert sum(line.endswith("(finished before)") for line in lines) == 3
    rows = victim.read_metrics()
    assert [r["episode"] for r in rows] == [-1, 0, 1]
    final = checkpointed_buffer(victim)[:]
    assert len(final) == rows[-1]["total_env_steps"]
    torch.testing.assert_close(final[: len(saved)], saved)  # the same content, then more
    assert [r["status"] for r in read_summary(tmp_path)] == ["finished"] * 4


# -- bad input, and no Ray ------------------------------------------------------------------
def assert_one_line_error(capsys, argv, message: str) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("safetraj: error: "), captured.err
    assert message in lines[0], lines[0]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--seeds", "0-x"], "--seeds: '0-x' is not a seed; give integers >= 0 or ranges"),
        (["--seeds", "0-2", "1"], "--seeds: seed 1 is given twice"),
        (["--seeds", "0", "--safety", "shield"], "argument --safety: invalid choice: 'shield'"),
        (["--seeds", "0", "--safety", "none", "none"], "--safety: a mode is given twice"),
        (["--seeds", "0", "--name", "mine"], "--name gives every run the same experiment name"),
        (["--seeds", "0", "--episodes", "0"], "episodes must be an integer >= 1, got 0"),
        ([], "the following arguments are required: --seeds"),
    ],
)
def test_bad_sweep_options(capsys, tmp_path, extra, message):
    assert_one_line_error(capsys, ["sweep", "--output-dir", str(tmp_path / "s"), *extra], message)
    assert list(tmp_path.iterdir()) == []  # nothing created


def write_variants(path, text: str):
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a: {seed: 3}\n", "variant 'a' sets seed, which the sweep itself sets"),
        ("a: {num-path: 3}\n", "variant 'a' has unknown option(s) num_path; valid ones are"),
        ("a: [1, 2]\n", "variant 'a' must be a mapping of option: value"),
        ("", "names no variant"),
        ("a: {episodes: 0}\n", "episodes must be an integer >= 1, got 0"),
    ],
)
def test_bad_variants_are_refused_before_anything_runs(capsys, tmp_path, text, message):
    variants = write_variants(tmp_path / "variants.yaml", text)
    out = tmp_path / "s"
    argv = ["sweep", "--seeds", "0", "--output-dir", str(out), "--variants", variants]
    assert_one_line_error(capsys, argv, message)
    assert not out.exists()  # nothing created


def test_variants_run_every_mode_and_seed_as_experiments_of_their_own(tmp_path):
    variants = {"default": {}, "no-feedback": {"goal_feedback": False, "num_paths": 8}}
    plan = plan_sweep(
        {"episodes": 2},
        safety=["rejection", "none"],
        seeds=[0, 1],
        output_dir=str(tmp_path),
        resume=False,
        variants=variants,
    )
    assert [p.config.run_name for p in plan] == [
        f"{variant}-{mode}-seed{seed}"
        for variant in variants
        for mode in ("rejection", "none")
        for seed in (0, 1)
    ]
    for p in plan:  # the variant's options over the sweep's, the recipe's elsewhere
        changed = p.config.experiment.startswith("no-feedback")
        assert p.config.episodes == 2 and p.config.goal_feedback is not changed
        assert p.config.num_paths == (8 if changed else 256)
    with pytest.raises(ValueError, match="--name gives every run the same experiment name"):
        plan_sweep(
            {"name": "x"}, safety=["none"], seeds=[0], output_dir=str(tmp_path), resume=False,
            variants=variants,
        )  # fmt: skip


def test_the_ablation_example_plans_over_the_cartpole(tmp_path):
    variants = read_variants_file(EXAMPLES / "ablation.yaml")
    plan = plan_sweep(
        {"task": "cartpole"},
        safety=["rejection"],
        seeds=[0],
        output_dir=str(tmp_path),
        resume=False,
        variants=variants,
    )
    assert len(plan) == len(variants) >= 10 and "default" in variants and "paper" in variants
    assert {p.config.recipe for p in plan} == {"default", "paper"}


def test_existing_or_foreign_run_folders(capsys, tmp_path):
    existing = make_run(tmp_path / "cartpole-penalty-seed0", [0.0], [0], safety="penalty")
    argv = ["sweep", "--safety", "penalty", "--seeds", "0", "--output-dir", str(tmp_path)]
    assert_one_line_error(capsys, argv, "already exists; continue the sweep with --resume")
    assert_one_line_error(
        capsys,
        [*argv, "--resume", "--num-paths", "4"],
        "was trained with num_paths=256, got 4; resume a sweep with the options it started with",
    )
    assert [row["episode"] for row in existing.read_metrics()] == [-1]  # untouched


def test_a_folder_without_a_checkpoint_is_started_again(tmp_path):
    make_run(tmp_path / "cartpole-none-seed3", [0.0], [0], safety="none", seed=3)  # no checkpoint
    (item,) = plan_sweep({}, safety=["none"], seeds=[3], output_dir=str(tmp_path), resume=True)
    assert (item.config.run_name, item.action) == ("cartpole-none-seed3", "restart")


def test_without_ray_train_works_and_sweep_says_how_to_install(tmp_path):
    """Ray is made unimportable (MOCKED: ``sys.modules["ray"] = None``, as if not installed)
    in a fresh interpreter: the train path imports and builds, the sweep fails in one line."""
    code = f"""
import sys
sys.modules["ray"] = None  # test mock: no Ray
from torchrl_safetraj.cli import main
from torchrl_safetraj.tasks import get_task
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.experiment import build

build(TrainConfig(episodes=1, policy_steps=1, num_paths=4).resolve()).collector.shutdown()
sys.exit(main(["sweep", "--seeds", "0", "--output-dir", {str(tmp_path / "s")!r}]))
"""
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [f"safetraj: error: {NO_RAY}"]
    assert list(tmp_path.iterdir()) == []


# -- pieces ---------------------------------------------------------------------------------
def test_parse_seeds_reads_ranges_and_lists():
    assert parse_seeds(["0-7"]) == list(range(8))
    assert parse_seeds(["0,3,5", "9"]) == [0, 3, 5, 9]
    with pytest.raises(ValueError, match=r"--seeds: '-1' is not a seed"):
        parse_seeds(["-1"])


def test_open_runs_of_run_and_sweep_folders(tmp_path):
    a = make_run(tmp_path / "sweep" / "a", [0.0], [0])
    b = make_run(tmp_path / "sweep" / "b", [0.0], [0], seed=1)
    (tmp_path / "sweep" / "summary.csv").write_text("not a run\n")
    runs, default = open_runs([tmp_path / "sweep"])
    assert [run.path for run in runs] == [a.path, b.path]
    assert default == tmp_path / "sweep" / "plots.png"
    runs, default = open_runs([a.path, b.path])
    assert len(runs) == 2 and default == Path("safetraj-plots.png")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="is neither a run folder .* nor a sweep folder"):
        open_runs([tmp_path / "empty"])


def test_summary_of_a_run_not_started_yet(tmp_path):
    row = run_summary(TrainConfig(output_dir=str(tmp_path)).resolve())  # no folder at all
    assert (row["experiment"], row["seed"], row["episodes"]) == ("cartpole-rejection", 0, 0)
    assert (row["violating_episodes"], row["first_success"], row["wall_time_s"]) == (0, None, 0)
    assert math.isnan(row["final_return"])


def test_records_of_finished_runs_are_done_and_cannot_be_extended(tiny_sweep, tmp_path):
    # a finished sweep kept without its checkpoints: config.yaml and metrics.csv per run
    out, _ = tiny_sweep
    for name in RUNS:
        (tmp_path / name).mkdir()
        for kept in ("config.yaml", "metrics.csv"):
            shutil.copy(out / name / kept, tmp_path / name / kept)
    options = {**TINY_OPTIONS, "video": False, "episodes": 1, "threads": 1}
    plan = plan_sweep(
        options, safety=["penalty", "none"], seeds=[0, 1], output_dir=str(tmp_path), resume=True
    )
    assert [item.action for item in plan] == ["done"] * 4
    original = plan_sweep(
        options,
        safety=["penalty", "none"],
        seeds=[0, 1],
        output_dir=str(out),
        resume=True,
    )
    for kept, ran in zip(plan, original, strict=True):  # the same rows of summary.csv
        row, expected = run_summary(kept.config), run_summary(ran.config)
        assert row.pop("run_dir") == str(tmp_path / kept.config.run_name)
        assert expected.pop("run_dir") == str(out / ran.config.run_name)
        assert row == expected and row["episodes"] == 1
    options["episodes"] = 2
    with pytest.raises(
        ValueError,
        match=r"cartpole-penalty-seed0 holds only the record of a finished run \(config.yaml "
        r"and metrics.csv, no checkpoint\) of 1 policy episodes, which cannot be extended to "
        r"--episodes 2",
    ):
        plan_sweep(options, safety=["penalty"], seeds=[0], output_dir=str(tmp_path), resume=True)
    # the record of a run cut off before it finished: nothing to go on from, so it starts again
    cut = tmp_path / "cartpole-none-seed1"
    run = RunDir.open(cut, need_checkpoint=False)
    run.write_config(dataclasses.replace(run.read_config(), episodes=2))  # it was to run 2
    (item,) = plan_sweep(options, safety=["none"], seeds=[1], output_dir=str(tmp_path), resume=True)
    assert item.action == "restart"
