"""Real `-m` sweeps of the training command: failures recorded, exit codes, resumable sweeps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from shared_runs import copy_run

# no validation pictures and no train-split figure: nothing here reads them
TINY = [
    "debug=smoke",
    "callbacks.progress_bar=none",
    "callbacks.num_render_motions=0",
    "eval_train_split=false",
]


def sweep_args(sweep_dir: Path, *overrides: str) -> list[str]:
    return ["-m", *TINY, *overrides, f"hydra.sweep.dir={sweep_dir}"]


@pytest.fixture(scope="module")
def sweep(commands):
    """sweep(sweep_dir, *overrides): `motion-rvq-train -m` run to the end (any exit code)."""
    return lambda sweep_dir, *overrides: commands(
        "motion-rvq-train", *sweep_args(sweep_dir, *overrides), check=False
    )


def statuses(sweep_dir: Path) -> dict[str, dict]:
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(sweep_dir.glob("*/metrics.json"))}


GRID = ("trainer.max_steps=4", "model.num_quantizers=1,2", "model.num_embeddings=16,32")


@pytest.fixture(scope="module")
def grid(sweep, tmp_path_factory):
    """(the finished 2x2 sweep of GRID, its sweep directory): read it, never write into it."""
    sweep_dir = tmp_path_factory.mktemp("grid") / "sw"
    return sweep(sweep_dir, *GRID), sweep_dir


def test_a_2x2_sweep_leaves_four_completed_job_dirs(grid):
    proc, sweep_dir = grid
    assert proc.returncode == 0, proc.stderr[-2000:]
    jobs = statuses(sweep_dir)
    assert sorted(jobs) == ["0", "1", "2", "3"]
    assert all(m["status"] == "completed" and m["step"] == 4 for m in jobs.values())
    assert "4 of 4 jobs completed" in proc.stdout


def test_a_failing_job_is_recorded_the_others_complete_and_the_sweep_exits_non_zero(tmp_path, sweep):
    proc = sweep(tmp_path / "sw", "trainer.max_steps=4", "model.num_embeddings=1,16,32")
    assert proc.returncode != 0
    jobs = statuses(tmp_path / "sw")
    assert [jobs[j]["status"] for j in ("0", "1", "2")] == ["failed", "completed", "completed"]
    assert "num_embeddings=1" in jobs["0"]["error"]
    assert "2 of 3 jobs completed" in proc.stdout and "0 (failed)" in proc.stdout


@pytest.mark.slow
def test_an_interrupted_sweep_rerun_skips_finished_jobs_and_resumes_the_unfinished_one(
    tmp_path, sweep, commands
):
    sw = tmp_path / "sw"
    args = (
        "trainer.max_steps=20",
        "trainer.val_check_interval=10",
        "callbacks.checkpoint.every_n_train_steps=2",
        "model.num_quantizers=1,2",
    )
    commands.kill_when(  # job 0 done, job 1 under way
        "motion-rvq-train", *sweep_args(sw, *args), cwd=tmp_path / "cwd",
        ready=(sw / "1" / "checkpoints" / "last.ckpt").exists, what="job 1 saved a checkpoint",
    )  # fmt: skip
    first = statuses(sw)
    assert first["0"]["status"] == "completed" and first.get("1", {}).get("status") != "completed"
    done_mtime = (sw / "0" / "metrics.json").stat().st_mtime_ns

    again = sweep(sw, *args)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "0 is already completed; skipped" in again.stdout
    assert "resuming the unfinished job" in again.stdout
    assert (sw / "0" / "metrics.json").stat().st_mtime_ns == done_mtime  # not redone
    final = statuses(sw)
    assert final["1"]["status"] == "completed" and final["1"]["step"] == 20


def test_a_job_dir_holding_another_config_is_never_overwritten(tmp_path, sweep, grid):
    first, grid_dir = grid  # job 0: model.num_quantizers=1, model.num_embeddings=16
    assert first.returncode == 0, first.stderr[-2000:]
    sw = copy_run(grid_dir, tmp_path / "sw")
    before = (sw / "0" / "checkpoints" / "last.ckpt").read_bytes()
    other = sweep(sw, "trainer.max_steps=4", "model.num_quantizers=1", "model.num_embeddings=32")
    assert other.returncode != 0
    assert "already holds a run of another config" in other.stderr
    assert "model.num_embeddings: saved 16, given 32" in other.stderr
    assert (sw / "0" / "checkpoints" / "last.ckpt").read_bytes() == before
    assert statuses(sw)["0"]["status"] == "completed"
    # nor its overrides, which Hydra rewrote for the refused job: the summary reads them
    assert (sw / "0" / ".hydra" / "overrides.yaml").read_text() == (
        grid_dir / "0" / ".hydra" / "overrides.yaml"
    ).read_text()


def test_a_rerun_that_leaves_an_override_out_is_refused_and_one_with_more_steps_continues(
    tmp_path, sweep, grid
):
    """The whole saved config is compared, not only the keys on the new command line: the grid
    without its trainer.max_steps=4 means debug=smoke's 10 steps, which continue each job from its
    last checkpoint; with model.num_quantizers left out (debug=smoke's 6) it is refused."""
    _, grid_dir = grid
    sw = copy_run(grid_dir, tmp_path / "sw")
    dropped = sweep(sw, "model.num_embeddings=16,32")
    assert dropped.returncode != 0 and "model.num_quantizers: saved 1, given 6" in dropped.stderr
    assert statuses(sw) == statuses(grid_dir)
    more = sweep(sw, *GRID[1:])
    assert more.returncode == 0, more.stderr[-2000:]
    assert more.stdout.count("resuming the unfinished job") == 4
    assert all(m["status"] == "completed" and m["step"] == 10 for m in statuses(sw).values())


@pytest.mark.slow
def test_a_sweep_with_the_subprocess_ddp_launcher_runs_each_job_once_with_both_ranks(tmp_path, sweep):
    """trainer=ddp starts the other ranks as new processes of the command; under -m they must
    run their job, not the sweep again (the Hydra multirun + Lightning ddp conflict), and a job
    that fails on its ranks is recorded without taking the sweep down or hanging it."""
    proc = sweep(
        tmp_path / "sw",
        "trainer=ddp",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        "trainer.precision=32-true",
        "trainer.max_steps=4",
        "optim.warmup_steps=0",
        "optim.lr=1e30,2e-4",
    )
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "sw").iterdir() if p.is_dir()) == ["0", "1"]
    jobs = statuses(tmp_path / "sw")
    assert jobs["0"]["status"] == "failed" and "NonFiniteLossError" in jobs["0"]["error"]
    assert jobs["1"]["status"] == "completed" and jobs["1"]["step"] == 4
    assert (proc.stdout + proc.stderr).count("Starting with 2 processes") == 2  # each job, both ranks
    assert "1 of 2 jobs completed" in proc.stdout
