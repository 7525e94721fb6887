"""One job per run directory, and a full disk: real trainings into one directory, a killed
holder's lock taken over by `resume=`, and a resumed run whose file size limit (RLIMIT_FSIZE) is
below a checkpoint's size; the lock's rules on their own (dead PIDs, other machines, races)."""

from __future__ import annotations

import json
import os
import resource
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from motion_rvq.runs.lock import RUN_LOCK, STALE_AFTER_S, RunDirLocked, RunLock, own_file, read_holder
from motion_rvq.training.checkpoints import load_checkpoint, no_space_left


def last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip() and not ln.startswith("[")]
    return lines[-1] if lines else ""


def wait_for_holder(run_dir: Path, *procs: subprocess.Popen, timeout: float = 300) -> subprocess.Popen:
    """The one of `procs` that holds `run_dir`'s lock, once one does."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            holder = read_holder(run_dir / RUN_LOCK)
        except RunDirLocked:
            holder = None
        for proc in procs:
            if holder is not None and holder.pid == proc.pid:
                return proc
            assert proc.poll() is None, f"a process ended ({proc.returncode}) before one held the lock"
        time.sleep(0.05)
    raise AssertionError(f"no lock on {run_dir} after {timeout} s")


@dataclass
class Ended:
    """A command run to its end: its exit code, output and wall time."""

    pid: int
    returncode: int
    stdout: str
    stderr: str
    seconds: float


def files(run_dir: Path) -> dict[str, tuple[int, int]]:
    """{relative path: (size, mtime in ns)} of every file under `run_dir`."""
    return {
        p.relative_to(run_dir).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in run_dir.rglob("*")
        if p.is_file()
    }


# ------------------------------------------------------------------ two trainings, one directory
@pytest.fixture(scope="module")
def two_trainings(commands, tiny_training) -> dict:
    """`motion-rvq-train ... hydra.run.dir=D` twice, started together: the first to take the
    lock is "first", the other "second".

    The first is paused (SIGSTOP) from the moment it holds the lock until the second has ended,
    so that the second meets it running however slow the machine is; a pause changes nothing
    of what the first computes."""
    cwd = commands.fresh_dir()
    run_dir = cwd / "run"
    args = [*tiny_training, "trainer.max_steps=5", f"hydra.run.dir={run_dir}"]  # no pictures, no train split
    start = time.perf_counter()
    procs = [
        commands.popen(
            "motion-rvq-train", *args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    ended = {}
    try:
        first = wait_for_holder(run_dir, *procs)
        (second,) = (proc for proc in procs if proc is not first)
        os.kill(first.pid, signal.SIGSTOP)
        try:
            before = files(run_dir)
            out, err = second.communicate(timeout=300)
            ended["second"] = Ended(second.pid, second.returncode, out, err, time.perf_counter() - start)
            after = files(run_dir)
        finally:
            os.kill(first.pid, signal.SIGCONT)
        out, err = first.communicate(timeout=600)
        ended["first"] = Ended(first.pid, first.returncode, out, err, time.perf_counter() - start)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    print(f"first training {ended['first'].seconds:.1f} s, second (refused) {ended['second'].seconds:.1f} s")
    return {"run_dir": run_dir, **ended, "before": before, "after": after}


def test_a_second_training_into_the_same_run_dir_exits_at_once_naming_the_first(two_trainings):
    second, first, run_dir = two_trainings["second"], two_trainings["first"], two_trainings["run_dir"]
    assert second.returncode == 1
    line = last_line(second.stderr)
    assert line.startswith(f"motion-rvq-train: {run_dir} is in use by another run: PID {first.pid} "), line
    assert f"on {socket.gethostname()} since " in line and "motion-rvq-train " in line, line
    assert f"lock file {run_dir / RUN_LOCK}" in line, line
    assert "Traceback" not in second.stderr
    # it wrote nothing of the run's own: only what Hydra writes before any motion-rvq code runs
    before, after = two_trainings["before"], two_trainings["after"]
    changed = {name for name in before.keys() | after.keys() if before.get(name) != after.get(name)}
    assert changed <= {".hydra/config.yaml", ".hydra/hydra.yaml", ".hydra/overrides.yaml", "train.log"}, (
        changed
    )


def test_the_first_training_ends_as_it_would_alone(two_trainings):
    first, run_dir = two_trainings["first"], two_trainings["run_dir"]
    assert first.returncode == 0, first.stderr[-3000:]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["step"] == 5
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [
        "best-step000005.ckpt",
        "last.ckpt",
    ]
    assert len(list((run_dir / "tensorboard").glob("events.out.tfevents.*"))) == 1
    assert load_checkpoint(run_dir / "checkpoints" / "last.ckpt")["global_step"] == 5
    assert not list(run_dir.glob(f"*{RUN_LOCK}*")), "the lock is given back at the end"


# ------------------------------------------------- a killed holder, then a resume onto a full disk
HOLD = (
    "import sys, time; from motion_rvq.runs.lock import RunLock; RunLock(sys.argv[1]).take(); time.sleep(600)"
)


# `LIMITED limit command args...`: the command with files of at most `limit` bytes, a write past it
# failing with EFBIG (the signal that would kill the process ignored), as a full disk fails it with ENOSPC
LIMITED = (
    "import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
    "resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]),) * 2); os.execv(sys.argv[2], sys.argv[2:])"
)


@pytest.fixture(scope="module")
def resumed_onto_a_full_disk(two_trainings, commands) -> dict:
    """The run directory's lock held by a process that is then SIGKILLed; then `resume=` of
    the run for one more step, with room for files of half a checkpoint's size only."""
    run_dir = two_trainings["run_dir"]
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)])
    wait_for_holder(run_dir, holder, timeout=60)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    left = read_holder(run_dir / RUN_LOCK)
    checkpoint_size = (run_dir / "checkpoints" / "last.ckpt").stat().st_size
    resume = commands.argv("motion-rvq-train", f"resume={run_dir}", "trainer.max_steps=6")
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", LIMITED, str(checkpoint_size // 2), *resume],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=run_dir.parent,
    )
    print(f"resumed run onto a full disk {time.perf_counter() - start:.1f} s")
    return {"run_dir": run_dir, "holder": holder, "left": left, "proc": proc, "size": checkpoint_size}


def test_the_lock_of_a_killed_holder_is_taken_over_by_resume(resumed_onto_a_full_disk):
    killed, proc = resumed_onto_a_full_disk["holder"], resumed_onto_a_full_disk["proc"]
    run_dir = resumed_onto_a_full_disk["run_dir"]
    assert resumed_onto_a_full_disk["left"].pid == killed.pid  # a SIGKILL leaves the lock behind
    assert f"took over {run_dir / RUN_LOCK} from a job that is gone: PID {killed.pid} " in proc.stdout
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["step"] == 6, metrics  # it continued the run from step 5
    assert not list(run_dir.glob(f"*{RUN_LOCK}*")), "the lock is given back when the run fails"


def test_a_full_disk_names_the_file_the_room_the_last_good_checkpoint_and_how_to_resume(
    resumed_onto_a_full_disk,
):
    proc, run_dir = resumed_onto_a_full_disk["proc"], resumed_onto_a_full_disk["run_dir"]
    last = run_dir / "checkpoints" / "last.ckpt"
    assert proc.returncode == 1
    line = last_line(proc.stderr)
    head = f"motion-rvq-train failed: no space left writing {last} (about "
    assert line.startswith(head), line
    needed = float(line[len(head) :].split(" MB needed)")[0])
    assert needed == pytest.approx(resumed_onto_a_full_disk["size"] / 1e6, rel=0.2)
    assert line.endswith(
        f"; the last good checkpoint is {last} (step 5); free some space, then continue with: "
        f"motion-rvq-train resume={run_dir}"
    ), line
    assert "Traceback" not in proc.stderr and "inline_container" not in proc.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "failed"
    assert metrics["error"].startswith(f"NoSpaceLeft: no space left writing {last} (about "), metrics
    assert load_checkpoint(last)["global_step"] == 5  # the last good checkpoint survived, whole
    assert not list((run_dir / "checkpoints").glob(".*.tmp"))


@contextmanager
def file_size_limit(limit: int):
    """This process's files limited to `limit` bytes while the block runs (as `LIMITED` does)."""
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


# TensorBoard's writer thread ends by raising its write's error, which the next write raises again
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_full_disk_writing_metrics_json_or_tensorboard_events_names_the_file(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from motion_rvq.training.callbacks import write_metrics

    metrics = tmp_path / "metrics.json"
    writer = SummaryWriter(str(tmp_path / "tensorboard"))
    with file_size_limit(65536):
        with pytest.raises(OSError) as metrics_error:
            write_metrics(metrics, "running", 3, {f"val/figure{i}": 1.0 for i in range(4000)})
        with pytest.raises(OSError) as events_error:
            for step in range(100_000):
                writer.add_scalar("train/loss", 1.0, step)
                writer.flush()
    with pytest.raises(OSError):
        writer.close()  # the writer's thread died with its write
    for thread in threading.enumerate():  # its end reported here, while the warning is filtered
        if type(thread).__name__ == "_AsyncWriterThread":
            thread.join(timeout=10)
    assert (
        str(no_space_left(metrics_error.value, tmp_path))
        == f"no space left writing {metrics} (about 0.1 MB needed)"
    )
    (events,) = (tmp_path / "tensorboard").glob("events.out.tfevents.*")
    assert (
        str(no_space_left(events_error.value, tmp_path))
        == f"no space left writing {events} (about 0.1 MB needed)"
    )
    assert not metrics.exists() and not list(tmp_path.glob(".metrics.json.*"))  # nothing half-written left


# ------------------------------------------------------------------------------ the lock's rules
def test_a_live_holder_is_refused_and_its_lock_given_back_at_the_end(tmp_path):
    with RunLock(tmp_path) as lock:
        with pytest.raises(RunDirLocked, match=rf"PID {os.getpid()} on .*; lock file {tmp_path / RUN_LOCK}"):
            RunLock(tmp_path).take()
        assert read_holder(lock.path).pid == os.getpid()
    assert list(tmp_path.iterdir()) == []
    with RunLock(tmp_path) as again:  # free again
        assert read_holder(again.path).token == again.holder.token


def rewrite(lock_path: Path, **changes) -> None:
    record = json.loads(lock_path.read_text())
    lock_path.write_text(json.dumps({**record, **changes}))  # the holder's own file is the same inode


def test_a_pid_now_of_another_process_is_a_dead_holder(tmp_path):
    with RunLock(tmp_path) as old:
        rewrite(old.path, started="1")  # this PID, started at another time: a dead job's PID reused
        new = RunLock(tmp_path)
        try:
            dead = new.take()
            assert dead is not None and dead.token == old.holder.token
            old.release()  # a job thought dead gives back nothing of its successor's
            assert read_holder(tmp_path / RUN_LOCK).token == new.holder.token
        finally:
            new.release()


def test_another_machines_lock_is_taken_over_only_after_its_heartbeat_stops(tmp_path):
    with RunLock(tmp_path) as other:
        rewrite(other.path, host="node-elsewhere", pid=1)
        with pytest.raises(RunDirLocked, match=r"PID 1 on node-elsewhere .* last heartbeat was \d+ s ago"):
            RunLock(tmp_path).take()
        stale = time.time() - STALE_AFTER_S - 60
        os.utime(own_file(other.path, other.holder.token), (stale, stale))
        new = RunLock(tmp_path)
        try:
            dead = new.take()
            assert dead is not None and dead.host == "node-elsewhere" and dead.token == other.holder.token
        finally:
            new.release()


RACE = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from motion_rvq.runs.lock import RunDirLocked, RunLock

    run_dir, go = Path(sys.argv[1]), Path(sys.argv[2])
    lock = RunLock(run_dir)
    print("ready", flush=True)
    while not go.exists():
        time.sleep(0.001)
    try:
        lock.take()
    except RunDirLocked:
        print("refused", flush=True)
        sys.exit(0)
    print("won", flush=True)
    time.sleep(1)  # still held while the others try
    lock.release()
    """
)


def test_of_several_processes_taking_over_one_dead_lock_exactly_one_wins(tmp_path):
    run_dir, go = tmp_path / "run", tmp_path / "go"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)])
    wait_for_holder(run_dir, holder, timeout=60)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    racers = [
        subprocess.Popen(
            [sys.executable, "-c", RACE, str(run_dir), str(go)], stdout=subprocess.PIPE, text=True
        )
        for _ in range(6)
    ]
    assert [proc.stdout.readline().strip() for proc in racers] == ["ready"] * len(racers)
    go.touch()
    results = sorted(proc.communicate(timeout=60)[0].strip() for proc in racers)
    assert results == ["refused"] * 5 + ["won"], results
