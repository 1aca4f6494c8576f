"""RunDir: creation only after validation, metrics round trip, truncation, opening, atomic
writes, the writer's lock, verified and rotated checkpoints."""

from __future__ import annotations

import errno
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torchrl.checkpoint import Checkpoint
from torchrl.checkpoint._checkpoint import StateDictCheckpointAdapter

import torchrl_safetraj.trainers.run_dir as run_dir
from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.metrics import METRIC_COLUMNS
from torchrl_safetraj.trainers.run_dir import RunDir, RunError


def _row(episode: int, **values) -> dict:
    row = {key: math.nan for key in METRIC_COLUMNS}
    row.update(episode=episode, phase="policy", env_steps=50, total_env_steps=50 * (episode + 2))
    row.update(values)
    return row


@pytest.fixture
def config() -> TrainConfig:
    return TrainConfig(episodes=2).resolve()


def test_create_writes_config_and_identity(tmp_path, config):
    run = RunDir.create(tmp_path / "a" / "b", config)
    assert run.read_config() == config
    assert len(run.info()["wandb_id"]) == 12
    assert sorted(p.name for p in run.path.iterdir()) == [".lock", "config.yaml", "run.json"]
    assert run.lock_path.read_text() == f"{os.getpid()}\n"  # created locked by its writer


def test_a_config_written_before_num_inducing_was_a_recipe_option_reads_as_the_exact_gp(
    tmp_path, config
):
    run = RunDir.create(tmp_path / "old", config)
    text = run.config_path.read_text()
    assert "num_inducing: 100\n" in text
    run.config_path.write_text(text.replace("num_inducing: 100\n", "num_inducing: null\n"))
    assert run.read_config().num_inducing == 0  # null was the exact GP, not "the recipe's"


def test_a_config_written_before_an_option_existed_reads_with_what_ran_then(tmp_path):
    config = TrainConfig(task="panda", output_dir=str(tmp_path)).resolve()
    run = RunDir.create(tmp_path / "old", config)
    text = run.config_path.read_text()
    for line in ("gp_inducing: greedy\n", "gp_refine_iter: 0\n"):
        assert line in text
        text = text.replace(line, "")
    run.config_path.write_text(text)
    old = run.read_config()
    assert (old.gp_inducing, old.gp_refine_iter) == ("learned", 10)


def test_metrics_round_trip_keeps_nan_ints_and_text(tmp_path, config):
    run = RunDir.create(tmp_path / "run", config)
    run.append_metrics(_row(-1, phase="random", **{"return": -0.25}))
    run.append_metrics(_row(0, **{"return": 3.5, "expected_return": 4.0, "num_data": 13}))
    rows = run.read_metrics()
    assert [r["episode"] for r in rows] == [-1, 0]
    assert rows[0]["phase"] == "random" and rows[0]["return"] == -0.25
    assert math.isnan(rows[0]["expected_return"]) and rows[1]["expected_return"] == 4.0
    assert rows[1]["num_data"] == 13 and isinstance(rows[1]["num_data"], int)
    header = run.metrics_path.read_text().splitlines()[0]
    assert header == ",".join(METRIC_COLUMNS)


def test_a_metrics_file_without_todays_columns_cannot_be_continued(tmp_path, config):
    run = RunDir.create(tmp_path / "run", config)
    run.append_metrics(_row(0))
    run.check_metrics_columns()  # today's file passes
    today = run.metrics_path.read_text()
    run.metrics_path.write_text(today.replace("model_fit_s", "gp_fit_s"))  # an older name
    with pytest.raises(ValueError, match=r"lacks the columns \['model_fit_s'\]"):
        run.check_metrics_columns()
    run.metrics_path.write_text(today)
    header, row = today.splitlines()
    keep = [i for i, key in enumerate(header.split(",")) if key != "min_margin"]
    drop = lambda line: ",".join(line.split(",")[i] for i in keep)  # noqa: E731
    run.metrics_path.write_text(f"{drop(header)}\n{drop(row)}\n")
    with pytest.raises(ValueError, match=r"lacks the columns \['min_margin'\].*start a new run"):
        run.check_metrics_columns()


def test_truncate_drops_rows_written_after_the_checkpoint(tmp_path, config):
    run = RunDir.create(tmp_path / "run", config)
    for episode in range(-1, 3):
        run.append_metrics(_row(episode))
    run.truncate_metrics(2)
    assert [r["episode"] for r in run.read_metrics()] == [-1, 0]
    run.truncate_metrics(5)  # nothing to drop
    assert len(run.read_metrics()) == 2


def test_check_new_refuses_existing_runs_and_files(tmp_path, config):
    RunDir.create(tmp_path / "run", config)
    with pytest.raises(ValueError, match=r"already exists; continue it with --resume"):
        RunDir.check_new(tmp_path / "run")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=r"exists and is not a directory"):
        RunDir.check_new(tmp_path / "file")
    with pytest.raises(ValueError, match=r"file is not a directory"):
        RunDir.check_new(tmp_path / "file" / "run")
    RunDir.check_new(tmp_path / "empty-is-fine")
    assert not (tmp_path / "empty-is-fine").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into read-only folders")
def test_check_new_refuses_read_only_parent(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    with pytest.raises(ValueError, match=r"is not writable .*choose another --output-dir"):
        RunDir.check_new(locked / "run")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_check_new_refuses_unwritable_filesystem():
    with pytest.raises(ValueError, match=r"is not writable"):
        RunDir.check_new("/proc/safetraj-run")


def test_open_validates(tmp_path, config):
    with pytest.raises(ValueError, match=r"does not exist"):
        RunDir.open(tmp_path / "missing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match=r"is not a safetraj run folder \(no config.yaml\)"):
        RunDir.open(tmp_path / "plain")
    RunDir.create(tmp_path / "new", config)
    with pytest.raises(ValueError, match=r"has no checkpoint yet"):
        RunDir.open(tmp_path / "new")
    assert RunDir.open(tmp_path / "new", need_checkpoint=False).read_config() == config


# -- atomic writes -------------------------------------------------------------------------
def test_a_failed_metrics_write_leaves_the_old_file_whole(tmp_path, config, monkeypatch):
    run = RunDir.create(tmp_path / "run", config)
    run.append_metrics(_row(-1))
    before = run.metrics_path.read_bytes()

    def full_disk(src, dst):  # TEST MOCK: the rename onto metrics.csv fails
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(run_dir.os, "replace", full_disk)
    with pytest.raises(OSError, match="No space left"):
        run.append_metrics(_row(0))
    assert run.metrics_path.read_bytes() == before
    assert sorted(p.name for p in run.path.iterdir()) == [
        ".lock",
        "config.yaml",
        "metrics.csv",
        "run.json",
    ]  # no temporary file left behind


# -- the writer's lock ---------------------------------------------------------------------
# another writer, as RunDir.lock takes the lock (flock on .lock, its PID inside), without the
# seconds of importing torch; tests/test_cli.py has a real safetraj process as the holder
HOLD_LOCK = """
import fcntl, os, sys, time
with open(os.path.join(sys.argv[1], ".lock"), "a+") as f:
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    f.truncate(0)
    f.write(f"{os.getpid()}\\n")
    f.flush()
    print("locked", flush=True)
    time.sleep(60)
"""


def test_a_second_writer_is_refused_naming_the_first_ones_pid(tmp_path, config):
    run = RunDir.create(tmp_path / "run", config)
    run.unlock()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(run.path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(
            ValueError, match=rf"being written by another process \(PID {holder.pid}\)"
        ):
            RunDir.open(run.path, need_checkpoint=False).lock()
    finally:
        holder.kill()
        holder.wait()
    RunDir(run.path).lock()  # the kernel dropped the dead holder's lock


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path, config):
    run = RunDir.create(tmp_path / "run", config)
    run.unlock()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    run.lock_path.write_text(dead.stdout)  # a lock file left by a killed run
    again = RunDir(run.path)
    again.lock()
    assert run.lock_path.read_text() == f"{os.getpid()}\n"
    again.lock()  # taking a held lock again is a no-op
    with pytest.raises(ValueError, match=rf"another process \(PID {os.getpid()}\)"):
        RunDir(run.path).lock()  # another writer in this process is refused too
    again.unlock()
    RunDir(run.path).lock()


# -- checkpoints ---------------------------------------------------------------------------
def _weights(path) -> torch.Tensor:
    net = torch.nn.Linear(3, 2)
    Checkpoint(net=net).load(path)
    return net.weight.detach()


@pytest.fixture
def two_checkpoints(tmp_path, config) -> RunDir:
    run = RunDir.create(tmp_path / "run", config)
    for episode, value in enumerate((1.0, 2.0)):
        run.save_checkpoint(_checkpoint_of(value), metadata={"episodes_done": episode + 1})
    return run


def test_checkpoints_rotate_and_carry_their_file_list(two_checkpoints):
    run = two_checkpoints
    assert run.latest_checkpoint() == run.checkpoint_path
    assert run.checkpoint_metadata() == {"episodes_done": 2}
    assert run.checkpoint_metadata(run.previous_checkpoint_path) == {"episodes_done": 1}
    assert (_weights(run.checkpoint_path) == 2.0).all()
    assert (_weights(run.previous_checkpoint_path) == 1.0).all()
    files = json.loads((run.checkpoint_path / "files.json").read_text())
    assert "manifest.json" in files and len(files) >= 2
    assert not [p for p in run.path.iterdir() if p.name.startswith(".checkpoint")]


def _payload(path) -> Path:
    """The largest tensor file of a checkpoint (not its manifest or file list)."""
    files = [p for p in path.rglob("*") if p.is_file() and p.suffix != ".json"]
    return max(files, key=lambda p: p.stat().st_size)


def test_a_truncated_checkpoint_is_reported_and_the_previous_one_used(two_checkpoints):
    run = two_checkpoints
    payload = _payload(run.checkpoint_path)
    size = payload.stat().st_size
    payload.write_bytes(payload.read_bytes()[: size // 2])
    with pytest.warns(
        RuntimeWarning,
        match=rf"is damaged: .* has {size // 2} bytes, expected {size}; resuming from the previous one, .*checkpoint.prev",
    ):
        assert run.latest_checkpoint() == run.previous_checkpoint_path
    assert run.checkpoint_metadata(run.previous_checkpoint_path) == {"episodes_done": 1}


def test_no_usable_checkpoint_is_an_error_naming_both(two_checkpoints):
    run = two_checkpoints
    for path in (run.checkpoint_path, run.previous_checkpoint_path):
        payload = _payload(path)
        payload.write_bytes(b"x" + payload.read_bytes()[1:])  # same size, other bytes
    with pytest.raises(
        ValueError,
        match=r"no usable checkpoint: .*checkpoint is damaged: .* does not match its checksum; .*checkpoint.prev is damaged",
    ):
        run.latest_checkpoint()


def test_a_checkpoint_without_a_file_list_is_refused(two_checkpoints):
    run = two_checkpoints  # another version's checkpoints: no files.json to verify them by
    for path in (run.checkpoint_path, run.previous_checkpoint_path):
        (path / "files.json").unlink()
    with pytest.raises(ValueError, match=r"no usable checkpoint: .*checkpoint has no files.json"):
        run.latest_checkpoint()


def test_a_full_disk_during_a_checkpoint_write_keeps_the_previous_one(two_checkpoints, monkeypatch):
    run = two_checkpoints
    before = {p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()}
    write = StateDictCheckpointAdapter.save

    def fills_the_disk(self, *args, **kwargs):  # TEST MOCK: the disk fills up mid-write
        write(self, *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(StateDictCheckpointAdapter, "save", fills_the_disk)
    with pytest.raises(
        RunError,
        match=r"cannot write the checkpoint of .* \(No space left on device\); the last checkpoint, .*checkpoint, is intact\. Free some space and continue with: safetraj train --resume",
    ):
        run.save_checkpoint(_checkpoint_of(3.0), metadata={"episodes_done": 3})
    after = {p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()}
    assert after == before  # nothing half-written, nothing lost
    assert run.latest_checkpoint() == run.checkpoint_path


def _checkpoint_of(value: float) -> Checkpoint:
    net = torch.nn.Linear(3, 2)
    torch.nn.init.constant_(net.weight, value)
    return Checkpoint(net=net)
