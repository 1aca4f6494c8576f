"""The ``safetraj`` command: tiny end-to-end runs, kill-and-resume, a second writer, extending
a run, evaluate, plot, bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
import yaml
from torchrl.checkpoint import Checkpoint
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

import torchrl_safetraj.cli as cli
import torchrl_safetraj.trainers.loop as loop
from torchrl_safetraj.cli import (
    OPTION_GROUPS,
    OTHER_GROUP,
    main,
    make_parser,
    option_group,
    prepare_train,
)
from torchrl_safetraj.safety import clopper_pearson_upper, quantile_upper
from torchrl_safetraj.trainers.config import TrainConfig, field_docs
from torchrl_safetraj.trainers.run_dir import RunDir, RunError

TINY = [
    "--policy-steps", "2",
    "--num-paths", "4",
    "--horizon", "15",
    "--num-centers", "5",
    "--gp-max-iter", "20",
    "--num-inducing", "10",
    "--no-progress",
    "--threads", "1",
]  # fmt: skip


def safetraj(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Runs ``python -m torchrl_safetraj`` in a subprocess (the console script's code path)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_SILENT": "true"}
    return subprocess.run(
        [sys.executable, "-m", "torchrl_safetraj", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def checkpointed_buffer(run: RunDir, size: int) -> TensorDictReplayBuffer:
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(size))
    with warnings.catch_warnings():  # a kill during a rotation leaves checkpoint.prev
        warnings.simplefilter("ignore", RuntimeWarning)
        path = run.latest_checkpoint()
    Checkpoint(replay_buffer=buffer).load(path, components=["replay_buffer"])
    return buffer


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> RunDir:
    """``safetraj train`` with 2 episodes, offline W&B, the default rejection mode."""
    out = tmp_path_factory.mktemp("cli")
    result = safetraj("train", "--episodes", "2", "--output-dir", str(out), *TINY)
    assert result.returncode == 0, result.stderr
    path = out / "cartpole-rejection-seed0"
    assert f"run folder: {path}" in result.stdout
    assert "done: 2 policy episodes" in result.stdout
    # --no-progress (and a pipe for stdout): one plain line per episode, no bars
    lines = [line for line in result.stdout.splitlines() if line.startswith("episode ")]
    assert [line.split(":")[0] for line in lines] == [
        "episode -1 (random)",
        "episode 0 (policy)",
        "episode 1 (policy)",
    ]
    assert lines[1].endswith(" s") and "rejected " in lines[1] and ", fit " in lines[1]
    assert "\r" not in result.stdout and "\r" not in result.stderr
    return RunDir(path)


def test_train_writes_the_run_folder(tiny_run):
    names = {p.name for p in tiny_run.path.iterdir()}
    assert {"config.yaml", "metrics.csv", "checkpoint", "plots.png", "eval_latest.gif"} <= names
    assert "wandb" in names  # offline W&B by default: no account, no network
    offline = list((tiny_run.path / "wandb").glob("offline-run-*"))
    assert len(offline) == 1 and list(offline[0].glob("run-*.wandb"))
    media = offline[0] / "files" / "media"
    assert list(media.glob("videos/eval/*.mp4")) and list(media.glob("images/plots_*.png"))
    rows = tiny_run.read_metrics()
    assert [r["episode"] for r in rows] == [-1, 0, 1]
    config = tiny_run.read_config()
    assert (config.safety, config.policy_steps, config.wandb) == ("rejection", 2, "offline")


def test_evaluate_prints_return_success_and_the_rates(tiny_run, tmp_path):
    video = tmp_path / "eval.gif"
    result = safetraj("evaluate", str(tiny_run.path), "--episodes", "2", "--video", str(video))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith("episode 0: return ") and "violation" in lines[0]
    assert "success" in lines[0] and "holds at end" in lines[0]
    summary = lines[2]
    assert "mean return" in summary and "success rate" in summary
    assert "holds-at-end rate" in summary and "violation rate" in summary
    assert "/2 episodes), mean final distance " in summary and ", smallest margin " in summary
    assert "min margin" in lines[0]
    assert video.stat().st_size > 0


def test_evaluate_behind_a_shield_that_never_acts_runs_the_policys_episodes(tiny_run):
    plain = safetraj("evaluate", str(tiny_run.path), "--episodes", "2")
    shielded = safetraj(
        "evaluate", str(tiny_run.path), "--episodes", "2", "--shield", "--shield-threshold", "1"
    )
    assert shielded.returncode == 0, shielded.stderr
    lines = shielded.stdout.strip().splitlines()
    assert all(line.endswith(", interventions 0") for line in lines[:2])
    returns = [line.split(", steps")[0] for line in lines[:2]]
    assert returns == [line.split(", steps")[0] for line in plain.stdout.splitlines()[:2]]
    assert ", shield interventions 0 in " in lines[2]


def test_evaluate_refuses_a_shield_without_paths(capsys, tiny_run):
    assert_one_line_error(
        capsys,
        ["evaluate", str(tiny_run.path), "--shield", "--shield-paths", "0"],
        "SafetyShield: num_paths must be",
    )


def test_certify_prints_the_bound_and_saves_the_report(tiny_run):
    result = safetraj("certify", str(tiny_run.path), "--rollouts", "40", "--confidence", "0.9")
    assert result.returncode == 0, result.stderr
    assert "of 40 imagined trajectories violate" in result.stdout
    assert "at confidence 0.9" in result.stdout and "first violations by step: " in result.stdout
    report = json.loads((tiny_run.path / "certificate.json").read_text())
    assert report["rollouts"] == 40 and report["confidence"] == 0.9
    assert len(report["first_violation_steps"]) == tiny_run.read_config().horizon
    assert sum(report["first_violation_steps"]) == report["violations"]
    k = report["violations"]
    assert report["bound"] == pytest.approx(clopper_pearson_upper(k, 40, 0.9))
    assert set(report["margin_quantiles"]) == {"0.01", "0.05", "0.5"}


def test_certify_on_shared_paths_bounds_the_functions_rates(tiny_run):
    result = safetraj("certify", str(tiny_run.path), "--rollouts", "600", "--starts-per-path", "10")
    assert result.returncode == 0, result.stderr
    assert "60 functions x 10 starts" in result.stdout
    report = json.loads((tiny_run.path / "certificate.json").read_text())
    counts = report["function_violations"]
    assert (
        report["starts_per_path"] == 10
        and len(counts) == 60
        and sum(counts) == report["violations"]
    )
    assert report["bound"] == quantile_upper([k / 10 for k in counts], 0.95)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("--rollouts", "0"), "--rollouts must be an integer >= 1, got 0"),
        (
            ("--rollouts", "100", "--starts-per-path", "3"),
            "rollouts=100 must be a multiple of starts_per_path=3 with at least 59 functions",
        ),
        (("--confidence", "1.5"), r"--confidence must lie in \(0, 1\), got 1.5"),
    ],
)
def test_certify_refuses_bad_settings(capsys, tiny_run, args, match):
    line = assert_one_line_error(capsys, ["certify", str(tiny_run.path), *args], "")
    assert re.search(match, line), line


def test_plot_several_runs(tiny_run, tmp_path):
    out = tmp_path / "both.png"
    assert main(["plot", str(tiny_run.path), str(tiny_run.path), "--output", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_summary_draws_the_runs_scores_beside_the_run(capsys, tiny_run):
    assert main(["plot", str(tiny_run.path), "--summary"]) == 0
    out = tiny_run.path / "summary.png"
    assert capsys.readouterr().out.strip() == f"plot: {out}"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert_one_line_error(
        capsys,
        ["plot", str(tiny_run.path), "--summary", "--calibration"],
        "argument --calibration: not allowed with argument --summary",
    )


def test_kill_mid_episode_then_resume_keeps_the_replay_buffer(tmp_path):
    """SIGKILL a run while it collects or optimises, then ``--resume`` it to the end."""
    run = RunDir(tmp_path / "cartpole-penalty-seed1")
    args = ["train", "--safety", "penalty", "--seed", "1", "--episodes", "5"]
    args += ["--output-dir", str(tmp_path), "--wandb", "disabled", "--no-video", *TINY]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "torchrl_safetraj", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    deadline = time.monotonic() + 120
    while len(run.read_metrics()) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL  # killed, not finished
    killed_rows = run.read_metrics()
    assert 3 <= len(killed_rows) < 6
    saved = checkpointed_buffer(run, 6 * 50)[:]
    assert 0 < len(saved) <= killed_rows[-1]["total_env_steps"]

    result = safetraj("train", "--resume", str(run.path), "--no-progress")
    assert result.returncode == 0, result.stderr
    rows = run.read_metrics()
    assert [r["episode"] for r in rows] == [-1, 0, 1, 2, 3, 4]
    # the rows up to the checkpoint survive unchanged; later ones were re-run
    kept = next(i for i, r in enumerate(rows) if r["total_env_steps"] == len(saved)) + 1
    assert repr(rows[:kept]) == repr(killed_rows[:kept])
    final = checkpointed_buffer(run, 6 * 50)[:]
    assert len(final) == rows[-1]["total_env_steps"]
    torch.testing.assert_close(final[: len(saved)], saved)  # same content, then more


# -- bad input: one line on stderr, exit code 2, no traceback, nothing created -----------
def assert_one_line_error(capsys, argv, message: str) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("safetraj: error: ") and "Traceback" not in captured.err
    assert message in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            ["--task", "hopper"],
            "Unknown task 'hopper'; valid tasks are: cartpole, panda, panda-low-ceiling, or 'package.module:factory'",
        ),
        (["--safety", "shield"], "unknown safety 'shield'; choose one of: rejection"),
        (["--episodes", "-3"], "episodes must be an integer >= 1, got -3"),
        (["--episodes", "three"], "argument --episodes: invalid int value: 'three'"),
        (["--lr", "0"], "lr must be a positive number, got 0.0"),
        (["--logger", "mlflow"], "unknown logger 'mlflow'; choose one of: wandb, tensorboard"),
        (["--threads", "0"], "threads must be an integer >= 1, got 0"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_train_options(capsys, tmp_path, extra, message):
    assert_one_line_error(capsys, ["train", "--output-dir", str(tmp_path), *extra], message)
    assert list(tmp_path.iterdir()) == []  # nothing created


def test_unwritable_output_dir(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert_one_line_error(
        capsys, ["train", "--output-dir", str(blocker / "runs")], "is not a directory"
    )
    if Path("/proc").is_dir():
        assert_one_line_error(capsys, ["train", "--output-dir", "/proc/runs"], "is not writable")
    assert blocker.read_text() == "not a folder"


def test_existing_run_is_not_overwritten(capsys, tiny_run):
    before = tiny_run.metrics_path.read_bytes()
    out = str(tiny_run.path.parent)
    assert_one_line_error(capsys, ["train", "--output-dir", out], "already exists; continue it")
    assert tiny_run.metrics_path.read_bytes() == before


def test_evaluate_refuses_a_ceiling_for_a_task_without_one(capsys, tiny_run):
    line = assert_one_line_error(
        capsys,
        ["evaluate", str(tiny_run.path), "--ceiling", "0.5"],
        "an option of a task with a ceiling",
    )
    assert "ceiling=0.5 with task 'cartpole'" in line


def test_bad_resume_folders(capsys, tmp_path, tiny_run):
    assert_one_line_error(
        capsys, ["train", "--resume", str(tmp_path / "missing")], "does not exist"
    )
    assert_one_line_error(capsys, ["train", "--resume", str(tmp_path)], "no config.yaml")
    before = tiny_run.metrics_path.read_bytes()
    line = assert_one_line_error(
        capsys, ["train", "--resume", str(tiny_run.path), "--task", "panda"], "another task"
    )
    assert "task='cartpole', got 'panda'" in line
    assert_one_line_error(
        capsys, ["train", "--resume", str(tiny_run.path), "--num-paths", "9"], "different"
    )
    assert tiny_run.metrics_path.read_bytes() == before
    old_version = before.decode().replace(",min_margin", ",retired_column", 1)
    tiny_run.metrics_path.write_bytes(old_version.encode())
    assert_one_line_error(
        capsys, ["train", "--resume", str(tiny_run.path)], "lacks the columns ['min_margin']"
    )
    assert tiny_run.metrics_path.read_bytes() == old_version.encode()
    tiny_run.metrics_path.write_bytes(before)


def test_bad_config_files(capsys, tmp_path):
    broken = tmp_path / "broken.yaml"
    broken.write_text("task: [cartpole\n")
    assert_one_line_error(capsys, ["train", "--config", str(broken)], "is not valid YAML")
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("task: cartpole\npaths: 3\n")
    assert_one_line_error(capsys, ["train", "--config", str(unknown)], "unknown option(s) paths")
    assert_one_line_error(
        capsys, ["train", "--config", str(tmp_path / "none.yaml")], "cannot read config file"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.yaml", "unknown.yaml"]


def test_bad_evaluate_and_plot_input(capsys, tmp_path, tiny_run):
    assert_one_line_error(capsys, ["evaluate", str(tmp_path / "nope")], "does not exist")
    assert_one_line_error(
        capsys, ["evaluate", str(tiny_run.path), "--episodes", "0"], "--episodes must be"
    )
    assert_one_line_error(
        capsys, ["plot", str(tiny_run.path), "--output", str(tmp_path / "p.jpg")], ".png file"
    )
    assert_one_line_error(
        capsys,
        ["evaluate", str(tiny_run.path), "--perturb"],
        "--perturb models the Panda robot (the paper's sim-to-real run); task 'cartpole' has",
    )


def test_evaluate_perturb_runs_a_panda_policy_on_other_robots_and_saves_the_report(tmp_path):
    result = safetraj(
        "train", "--task", "panda", "--episodes", "1", "--output-dir", str(tmp_path),
        "--policy-steps", "1", "--num-paths", "2", "--horizon", "3", "--num-centers", "3",
        "--gp-max-iter", "5", "--no-video", "--wandb", "disabled", "--no-progress",
        "--threads", "1",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    run = tmp_path / "panda-rejection-seed0"
    result = safetraj("evaluate", str(run), "--perturb", "--episodes", "2", "--seed", "7")
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stdout.strip().splitlines() if "argv[0]" not in line]
    assert lines[0].startswith("perturbed robot: relative=0.2, max_damping=0.5,")  # PyBullet's
    assert lines[0].endswith("seed 7")  # own "argv[0]=" lines (one per robot) are left out
    episodes = [line for line in lines if line.startswith("episode ")]
    assert len(episodes) == 2 and all("final distance" in line for line in episodes)
    report = json.loads((run / "evaluation-perturbed.json").read_text())
    assert report["seed"] == 7 and report["perturbation"]["sensor_noise"] == 0.01
    assert report["summary"]["episodes"] == 2 and len(report["episodes"]) == 2
    gains = [e["robot"]["position_gain"] for e in report["episodes"]]
    assert gains[0] != gains[1] and all(0.024 <= g <= 0.036 for g in gains[0])
    assert lines[-1] == f"report: {run / 'evaluation-perturbed.json'}"


def test_config_file_and_option_precedence(tmp_path):
    config_file = tmp_path / "cfg.yaml"
    config_file.write_text(yaml.safe_dump({"task": "cartpole", "num-paths": 7, "seed": 5}))
    args = make_parser().parse_args(
        ["train", "--config", str(config_file), "--seed", "6", "--output-dir", str(tmp_path)]
    )
    config, run, resume = prepare_train(args)
    assert (config.num_paths, config.seed, resume) == (7, 6, False)
    assert run.read_config() == config == TrainConfig.from_dict(config.to_dict()).resolve()


def test_help_lists_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for name in TrainConfig.__dataclass_fields__:
        assert "--" + name.replace("_", "-") in text


def _help_groups(command: str) -> dict[str, list[str]]:
    """``{group title: [dest, ..]}`` of ``safetraj COMMAND --help``."""
    commands = next(a for a in make_parser()._actions if a.dest == "command")
    parser = commands.choices[command]
    return {g.title: [a.dest for a in g._group_actions] for g in parser._action_groups}


@pytest.mark.parametrize("command", ["train", "sweep"])
def test_every_config_field_has_a_named_help_group(command):
    """A new TrainConfig field must be given a group in cli.OPTION_GROUPS."""
    groups = _help_groups(command)
    assert list(groups) == ["positional arguments", "options", *OPTION_GROUPS, OTHER_GROUP]
    assert groups[OTHER_GROUP] == [], (
        f"add these fields to cli.OPTION_GROUPS: {groups[OTHER_GROUP]}"
    )
    renamed = {"seed": "seeds"} if command == "sweep" else {}  # the sweep's --seed is seeds
    for name in TrainConfig.__dataclass_fields__:
        assert renamed.get(name, name) in groups[option_group(name)], name
    assert groups["task and recipe"][:2] == ["task", "recipe"]
    assert "gp_max_iter" in groups["model"] and "reward_width_start" in groups["search"]
    assert "checkpoint_interval" in groups["output"]
    if command == "sweep":  # its own --safety, --seeds, --output-dir, ..., in the same groups
        assert {"safety", "seeds"} <= set(groups["task and recipe"])
        assert {"output_dir", "threads", "progress"} <= set(groups["output"])


def test_a_field_without_a_group_lands_in_the_other_group(monkeypatch):
    @dataclasses.dataclass
    class Config(TrainConfig):
        brand_new: int = 3  #: a field no one has grouped yet.

    monkeypatch.setattr(cli, "TrainConfig", Config)
    monkeypatch.setattr(cli, "field_docs", lambda: {**field_docs(), "brand_new": "new."})
    assert option_group("brand_new") == OTHER_GROUP
    assert _help_groups("train")[OTHER_GROUP] == ["brand_new"]
    assert make_parser().parse_args(["train", "--brand-new", "4"]).brand_new == 4


def test_help_gives_each_default_once():
    commands = next(a for a in make_parser()._actions if a.dest == "command")
    train = commands.choices["train"]
    helps = {action.dest: action.help for action in train._actions}
    assert all((text or "").count("(default:") <= 1 for text in helps.values()), helps
    assert helps["horizon"].endswith("(default: the task's horizon)")
    assert helps["threads"].endswith("(default: $OMP_NUM_THREADS, else all cores)")
    assert helps["logger"].endswith("one of wandb, tensorboard, csv (default: 'wandb')")


# -- the run folder's writer, resume and extension ---------------------------------------
HOLD_LOCK = """
import sys, time
from torchrl_safetraj.trainers.run_dir import RunDir
run = RunDir(sys.argv[1])
run.lock()
print("locked", flush=True)
time.sleep(60)
"""


def test_a_second_writer_is_refused_in_one_line_naming_the_first(capsys, tiny_run):
    before = {p: p.read_bytes() for p in tiny_run.path.rglob("*") if p.is_file()}
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(tiny_run.path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert_one_line_error(
            capsys,
            ["train", "--resume", str(tiny_run.path), "--episodes", "3"],
            f"is being written by another process (PID {holder.pid})",
        )
    finally:
        holder.kill()
        holder.wait()
    after = {
        p: p.read_bytes() for p in tiny_run.path.rglob("*") if p.is_file() and p.name != ".lock"
    }
    assert after == {p: b for p, b in before.items() if p.name != ".lock"}


def test_resuming_a_finished_run_says_nothing_is_left(capsys, tiny_run):
    before = tiny_run.config_path.read_bytes(), tiny_run.metrics_path.read_bytes()
    assert main(["train", "--resume", str(tiny_run.path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{tiny_run.path}: nothing left to do, all 1 random and 2 policy")
    assert f"--resume {tiny_run.path} --episodes N (N > 2)" in out
    assert (tiny_run.config_path.read_bytes(), tiny_run.metrics_path.read_bytes()) == before


def test_resume_with_more_episodes_saves_the_new_count(tmp_path, tiny_run):
    copy = RunDir(shutil.copytree(tiny_run.path, tmp_path / "copy"))
    args = ["train", "--resume", str(copy.path), "--episodes", "4", "--threads", "1"]
    config, run, resume = prepare_train(make_parser().parse_args(args))
    run.unlock()
    assert resume and (config.episodes, config.threads) == (4, 1)
    assert copy.read_config() == config
    assert dataclasses.replace(config, episodes=2) == tiny_run.read_config()


def test_resume_with_fewer_episodes_than_done_is_refused(capsys, tiny_run):
    before = tiny_run.config_path.read_bytes()
    assert_one_line_error(
        capsys,
        ["train", "--resume", str(tiny_run.path), "--episodes", "1"],
        "has already run 2 policy episodes; --episodes must be at least 2",
    )
    assert tiny_run.config_path.read_bytes() == before


@pytest.mark.parametrize(
    ("stop", "code", "message"),
    [
        (KeyboardInterrupt(), 130, "safetraj: interrupted; continue with safetraj train --resume "),
        (RunError("the disk is full"), 1, "safetraj: error: the disk is full"),
    ],
)
def test_a_stopped_run_ends_with_one_line(capsys, tmp_path, monkeypatch, stop, code, message):
    def stopped(self):  # TEST MOCK: training stops at once (Ctrl-C, or a full disk)
        self.run.unlock()
        raise stop

    monkeypatch.setattr(loop.Run, "train", stopped)
    argv = ["train", "--output-dir", str(tmp_path), "--wandb", "disabled", *TINY]
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message), err
    if code == 130:  # the real folder, not a placeholder
        assert err[0].endswith(str(tmp_path / "cartpole-rejection-seed0"))
