"""RunDir: creation only after validation, metrics round trip, truncation, opening."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest

from torchrl_safetraj.trainers.config import TrainConfig
from torchrl_safetraj.trainers.hooks import METRIC_COLUMNS
from torchrl_safetraj.trainers.run_dir import RunDir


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
    assert sorted(p.name for p in run.path.iterdir()) == ["config.yaml", "run.json"]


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
