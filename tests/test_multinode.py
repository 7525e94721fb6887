"""Past one machine, for real: the README's multi-node torchrun recipe run as two "nodes" of one
CPU process each on the loopback address (gloo), each node its own torchrun; a rank killed or
hung mid-run; SIGTERM to one rank; and `trainer=ddp_cpu` (ddp_spawn) on the same data.

The recipe is read from the README and changed only where a CPU test must (one process per
node, gloo, 32-bit, this machine's address, a free port, the test's run directory) and in size
(`debug=smoke`: 10 steps, checkpoints and validations every 5).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import lightning as L
import pytest
import torch
from cores import cores_each
from readme_commands import snippets

from motion_rvq.runs.ddp import GLOO_TIMEOUT_S

TESTS = Path(__file__).resolve().parent
TINY = ["debug=smoke", "callbacks.progress_bar=none"]
CPU = ["trainer.accelerator=cpu", "trainer.precision=32-true"]  # the recipe's GPU settings, on CPU
HANG_GUARD_S = 300  # a run that takes longer has hung (not a figure)
# Each "node" gets its half of this machine's cores, as if it were a machine of its own (two
# nodes of the default intra-op threads would each use every core: 4 threads on 2 cores).
NODE_THREADS = cores_each(2)

# What the test changes in the README's recipe: one process per node, this machine, a free port,
# the test's run directory.
SUBSTITUTIONS = {
    r"--nproc-per-node=\S+": "--nproc-per-node=1",
    r"--node-rank=\S+": "--node-rank={node}",
    r"--master-addr=\S+": "--master-addr=127.0.0.1",
    r"--master-port=\S+": "--master-port={port}",
    r"trainer\.devices=\S+": "trainer.devices=1",
    r"hydra\.run\.dir=\S+": "hydra.run.dir={run_dir}",
}


class RankProbe(L.Callback):
    """Test-only (through `callbacks.extra`): each rank's weights and the step it ended at, in
    `out_dir`, a directory the test owns outside the run dir; and, when asked, rank
    `signal_rank` sends itself `signal_name` at the end of step `signal_step` (the time it did
    so in out_dir/signalled)."""

    def __init__(
        self, out_dir: str, signal_rank: int = -1, signal_step: int = -1, signal_name: str = ""
    ) -> None:
        self.out_dir = Path(out_dir)
        self.signal_rank, self.signal_step, self.signal_name = signal_rank, signal_step, signal_name

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / f"rank{trainer.global_rank}.pid").write_text(str(os.getpid()))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if (trainer.global_rank, trainer.global_step) == (self.signal_rank, self.signal_step):
            (self.out_dir / "signalled").write_text(repr(time.time()))
            os.kill(os.getpid(), getattr(signal, self.signal_name))

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._save(trainer, pl_module)

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        self._save(trainer, pl_module)

    def _save(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        state = {"step": trainer.global_step, "state": pl_module.state_dict()}
        torch.save(state, self.out_dir / f"rank{trainer.global_rank}.pt")


def probe(out_dir: Path, **signal_args: object) -> str:
    args = "".join(f",{key}:{value}" for key, value in signal_args.items())
    return f"callbacks.extra=[{{_target_:test_multinode.RankProbe,out_dir:'{out_dir}'{args}}}]"


# Imported first by every process of node 1 (sitecustomize): each write under WRITES_UNDER
# (a file opened for writing, a rename, a removal, a new directory) is listed in WRITES_LOG.
WRITE_AUDIT = textwrap.dedent(
    """
    import os, sys
    _log, _root = os.environ.get("WRITES_LOG"), os.environ.get("WRITES_UNDER")
    _WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
    _EVENTS = {"open", "os.rename", "os.replace", "os.remove", "os.rmdir", "os.mkdir", "os.link",
               "os.symlink", "os.truncate"}
    _busy = []

    def _under(path):
        if not isinstance(path, (str, bytes, os.PathLike)):
            return False
        path = os.path.abspath(os.fsdecode(path))
        return path.startswith(_root + os.sep)  # not the run dir itself: every node makes it

    def _audit(event, args):
        if event not in _EVENTS or _busy:
            return
        if event == "open" and not (isinstance(args[2], int) and args[2] & _WRITE):
            return
        written = [os.fsdecode(a) for a in args[:2] if _under(a)]
        if written:
            _busy.append(1)
            try:
                with open(_log, "a") as f:
                    f.write(f"{os.getpid()} {event} {' '.join(written)}\\n")
            finally:
                _busy.pop()

    if _log and _root:
        sys.addaudithook(_audit)
    """
)


@dataclass
class Nodes:
    """Two torchrun "nodes" run to the end: their exit codes (None: still running when the
    test killed it), when each ended, what each printed, and node 1's writes in the run dir."""

    run_dir: Path
    probe_dir: Path
    returncodes: list[int | None]
    ended: list[float | None]  # time.time() at exit
    took: float
    logs: list[str]
    node1_writes: list[str]

    def rank_state(self, rank: int) -> dict:
        return torch.load(self.probe_dir / f"rank{rank}.pt", weights_only=True)

    @property
    def metrics(self) -> dict:
        return json.loads((self.run_dir / "metrics.json").read_text())

    @property
    def signalled(self) -> float:
        return float((self.probe_dir / "signalled").read_text())


def readme_recipe() -> str:
    """The README's multi-node torchrun command (its `[needs: nodes]` torchrun line that starts a run)."""
    found = [
        s.text
        for s in snippets()
        if s.text.startswith("torchrun") and "nodes" in s.needs and "resume=" not in s.text
    ]
    assert len(found) == 1, f"expected one torchrun recipe marked [needs: nodes] in README.md, found {found}"
    return found[0]


def node_argv(node: int, port: int, run_dir: Path, overrides: list[str], resume: bool) -> list[str]:
    """The README's recipe for `node`, as this test runs it; with `resume`, its launcher part
    followed by `resume=<run dir>` (what continues a stopped run)."""
    text = readme_recipe()
    for pattern, value in SUBSTITUTIONS.items():
        value = value.format(node=node, port=port, run_dir=run_dir)
        text, count = re.subn(pattern, lambda _, value=value: value, text)
        assert count == 1, f"the README's torchrun recipe has not one {pattern}: {readme_recipe()}"
    argv = shlex.split(text)
    assert argv[0] == "torchrun" and "--nnodes=2" in argv and "trainer.num_nodes=2" in argv, text
    argv[0] = str(Path(sys.executable).with_name("torchrun"))
    if resume:
        argv = [*argv[: argv.index("motion_rvq.train") + 1], f"resume={run_dir}"]
    return [*argv, *([] if resume else [*CPU, *TINY]), *overrides]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_nodes(
    tmp: Path,
    run_dir: Path,
    *overrides: str,
    resume: bool = False,
    wait_for: tuple[int, ...] = (0, 1),
    **signal_args: object,
) -> Nodes:
    """Both nodes of the recipe, each a torchrun in its own working directory (its "machine"),
    with a RankProbe (`signal_args`: its signal_rank, signal_step, signal_name), to the end of
    the nodes in `wait_for`; whatever still runs then is killed."""
    audit = tmp / "audit"
    audit.mkdir(parents=True, exist_ok=True)
    (audit / "sitecustomize.py").write_text(WRITE_AUDIT)
    writes = tmp / "node1-writes.txt"
    probe_dir = tmp / "probe"
    path = os.pathsep.join(p for p in (str(audit), str(TESTS), os.environ.get("PYTHONPATH")) if p)
    port, procs, logs = free_port(), [], []
    start = time.time()
    for node in (0, 1):
        cwd = tmp / f"node{node}"
        cwd.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": str(NODE_THREADS)}
        if node == 1:
            env.update(WRITES_LOG=str(writes), WRITES_UNDER=str(run_dir))
        with open(cwd / "out.log", "w") as out:
            argv = node_argv(node, port, run_dir, [*overrides, probe(probe_dir, **signal_args)], resume)
            procs.append(subprocess.Popen(argv, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT))
        logs.append(cwd / "out.log")
    ended: list[float | None] = [None, None]
    try:
        while any(ended[n] is None for n in wait_for) and time.time() < start + HANG_GUARD_S:
            for n, proc in enumerate(procs):
                if ended[n] is None and proc.poll() is not None:
                    ended[n] = time.time()
            time.sleep(0.05)
    finally:
        for rank_pid in probe_dir.glob("rank*.pid"):  # torchrun starts each rank in its own session
            kill_rank(int(rank_pid.read_text()))
            rank_pid.unlink()
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
    return Nodes(
        run_dir=run_dir,
        probe_dir=probe_dir,
        returncodes=[proc.returncode if ended[n] is not None else None for n, proc in enumerate(procs)],
        ended=ended,
        took=max(t for t in ended if t is not None) - start,
        logs=[log.read_text() for log in logs],
        node1_writes=writes.read_text().splitlines() if writes.exists() else [],
    )


def kill_rank(pid: int) -> None:
    """SIGKILL the rank process `pid` if it still runs (and is a rank: its pid not reused)."""
    try:
        if b"motion_rvq.train" in Path(f"/proc/{pid}/cmdline").read_bytes():
            os.kill(pid, signal.SIGKILL)
    except (FileNotFoundError, ProcessLookupError):
        pass


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["state_dict"]


def assert_bitwise_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [key for key in a if not torch.equal(a[key], b[key])]
    assert not different, f"{len(different)} of {len(a)} tensors differ, e.g. {different[:3]}"


@pytest.fixture(scope="module")
def two_nodes(tmp_path_factory) -> Nodes:
    """The README's torchrun recipe on two loopback nodes, run to the end, uninterrupted."""
    tmp = tmp_path_factory.mktemp("two-nodes")
    nodes = run_nodes(tmp, tmp / "shared" / "runs" / "rvq-1")
    assert nodes.returncodes == [0, 0], "\n".join(log[-3000:] for log in nodes.logs)
    print(f"\ntwo-node run (10 steps): {nodes.took:.1f} s")
    return nodes


@pytest.mark.slow
def test_the_readme_torchrun_recipe_trains_two_loopback_nodes_into_one_run_dir_only_rank_0_writes(
    two_nodes,
):
    metrics = two_nodes.metrics
    assert metrics["status"] == "completed" and metrics["step"] == 10
    assert (two_nodes.run_dir / ".hydra" / "config.yaml").is_file()  # rank 0's
    assert two_nodes.node1_writes == []  # not .hydra/, train.log, checkpoints, metrics, events
    ranks = [two_nodes.rank_state(rank) for rank in (0, 1)]
    assert [r["step"] for r in ranks] == [10, 10]
    assert_bitwise_equal(ranks[0]["state"], ranks[1]["state"])
    assert_bitwise_equal(ranks[0]["state"], weights(two_nodes.run_dir / "checkpoints" / "last.ckpt"))


def test_the_process_group_timeout_reaches_every_ddp_strategy(compose):
    from motion_rvq.config.checks import validate_config
    from motion_rvq.config.schema import ConfigError
    from motion_rvq.training.fit import trainer_arguments

    def timeout(*overrides: str) -> timedelta:
        return trainer_arguments(compose("train", *overrides, outside_run=True))["strategy"]._timeout

    assert timeout("trainer=ddp_cpu") == timedelta(seconds=120)  # gloo's default here
    assert trainer_arguments(compose("train", "trainer=ddp_cpu"))["strategy"]._start_method == "spawn"
    assert timeout("trainer=ddp", "trainer.accelerator=cpu") == timedelta(seconds=120)
    assert timeout("trainer=ddp") == timedelta(minutes=30)  # NCCL: torch's default
    assert timeout("trainer=ddp", "ddp_timeout_s=7.5") == timedelta(seconds=7.5)
    assert "strategy" not in trainer_arguments(compose("train", outside_run=True))  # one process: untouched
    with pytest.raises(ConfigError, match=re.escape("ddp_timeout_s=0: expected a number in (0.0, inf)")):
        validate_config(compose("train", "ddp_timeout_s=0", outside_run=True))


def test_a_lost_rank_is_said_as_users_need_it_and_other_errors_are_left_alone(tmp_path):
    import torch.multiprocessing as mp

    from motion_rvq.runs.ddp import lost_rank

    t = timedelta(seconds=120)
    spawned = mp.ProcessExitedException("process 1 terminated with signal SIGKILL", 1, 4321, -9, "SIGKILL")
    assert str(lost_rank(spawned, 6, 2, 0, t, tmp_path)) == (
        "rank 1 of 2 ended (killed by SIGKILL); continue from the last checkpoint with: "
        f"motion-rvq-train resume={tmp_path}"
    )
    gone = RuntimeError("[gloo/transport/tcp/pair.cc:537] Read error [127.0.0.1]:5: Connection reset by peer")
    assert str(lost_rank(gone, 6, 2, 0, t, tmp_path)).startswith("lost rank 1 of 2 at step 6: the connection")
    assert lost_rank(RuntimeError("DataLoader timed out after 5 seconds"), 6, 2, 0, t, tmp_path) is None
    assert lost_rank(gone, 6, 1, 0, t, tmp_path) is None  # one process has no other rank


@pytest.mark.slow
def test_a_killed_rank_fails_the_run_within_the_timeout_and_its_resume_ends_bitwise_equal(
    tmp_path, two_nodes
):
    """SIGKILL to rank 1 (node 1, the rank that writes nothing) after its step 7: rank 0 must
    not hang in the next collective; the run resumes from step 5 to the uninterrupted result."""
    run_dir = tmp_path / "shared" / "rvq-1"
    killed = run_nodes(tmp_path / "killed", run_dir, signal_rank=1, signal_step=7, signal_name="SIGKILL")
    assert killed.returncodes[1] != 0, killed.logs[1][-2000:]
    waited = killed.ended[0] - killed.signalled
    print(f"\nkilled rank: survivor exited {waited:.1f} s after the SIGKILL; run {killed.took:.1f} s")
    assert killed.returncodes[0] != 0 and waited < GLOO_TIMEOUT_S + 30, killed.logs[0][-3000:]
    metrics = killed.metrics
    assert metrics["status"] == "failed" and metrics["step"] == 7
    assert metrics["error"].startswith("RankLost: lost rank 1 of 2 at step 7: the connection to it closed")
    assert f"resume={run_dir}" in metrics["error"]
    assert "RankLost: lost rank 1 of 2" in killed.logs[0]  # the survivor's one line says it too

    resumed = run_nodes(tmp_path / "resumed", run_dir, resume=True)
    assert resumed.returncodes == [0, 0], "\n".join(log[-3000:] for log in resumed.logs)
    print(f"resume (steps 5-10): {resumed.took:.1f} s")
    assert resumed.metrics["status"] == "completed" and resumed.metrics["step"] == 10
    assert resumed.metrics["val/mpjpe_mm"] == two_nodes.metrics["val/mpjpe_mm"]
    assert resumed.node1_writes == []
    final = weights(run_dir / "checkpoints" / "last.ckpt")
    assert_bitwise_equal(final, weights(two_nodes.run_dir / "checkpoints" / "last.ckpt"))


@pytest.mark.slow
def test_a_hung_rank_fails_the_run_after_ddp_timeout_s(tmp_path):
    """A rank that stops answering (SIGSTOP: a frozen process, or a machine gone from the
    network, whose connections stay open): rank 0 waits ddp_timeout_s, then fails, says why."""
    hung = run_nodes(
        tmp_path, tmp_path / "run", "ddp_timeout_s=8", wait_for=(0,),
        signal_rank=1, signal_step=2, signal_name="SIGSTOP",
    )  # fmt: skip
    waited = hung.ended[0] - hung.signalled
    print(f"\nhung rank: survivor exited {waited:.1f} s after the SIGSTOP; run {hung.took:.1f} s")
    assert hung.returncodes[0] != 0 and 8 <= waited < 8 + 30, hung.logs[0][-3000:]
    metrics = hung.metrics
    assert metrics["status"] == "failed"
    assert metrics["error"].startswith(
        "RankLost: lost rank 1 of 2 at step 2: no answer within ddp_timeout_s=8 s (it hung"
    ), metrics["error"]


@pytest.mark.slow
def test_sigterm_to_one_rank_stops_both_at_the_same_step_with_one_checkpoint(tmp_path):
    """SLURM's preemption notice, here to rank 1 alone after its step 2: the ranks agree on the
    stop in the next step (3) and read that agreement one step later (4: the host never waits
    for the device's queue for it), write last.ckpt once (before the periodic one at 5), and
    both exit 0."""
    stopped = run_nodes(tmp_path, tmp_path / "run", signal_rank=1, signal_step=2, signal_name="SIGTERM")
    print(f"\nSIGTERM to one rank: both nodes ended in {stopped.took:.1f} s")
    assert stopped.returncodes == [0, 0], "\n".join(log[-3000:] for log in stopped.logs)
    assert [stopped.rank_state(rank)["step"] for rank in (0, 1)] == [4, 4]
    metrics = stopped.metrics
    assert metrics["status"] == "interrupted" and metrics["step"] == 4
    checkpoints = stopped.run_dir / "checkpoints"
    assert [p.name for p in checkpoints.iterdir()] == ["last.ckpt"]
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["global_step"] == 4
    assert all("stopped by SIGTERM at step 4" in log for log in stopped.logs)
    assert stopped.node1_writes == []


@pytest.mark.slow
def test_trainer_ddp_cpu_runs_and_resumes_in_one_dir_and_ends_where_two_nodes_end(commands, request):
    """Two gloo processes (ddp_spawn): one run dir with one metrics.json and one last.ckpt, and a
    resumed run that continues to the new max_steps and ends where the two torchrun nodes end
    on the same data (to 1e-5). (Sweeps of DDP jobs: tests/test_sweeps.py, with trainer=ddp.)"""
    first = commands("motion-rvq-train", *TINY, "trainer=ddp_cpu", "trainer.max_steps=4", check=False)
    assert first.returncode == 0, first.stderr[-3000:]
    run = first.run_dir
    assert list((first.cwd / "outputs").glob("*/*")) == [run]  # one run dir, none from the other rank
    assert json.loads((run / "metrics.json").read_text())["step"] == 4
    assert sorted(p.name for p in (run / "checkpoints").glob("last*.ckpt")) == ["last.ckpt"]
    resumed = commands("motion-rvq-train", f"resume={run}", "trainer.max_steps=10", check=False)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["step"] == 10
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 10

    nodes: Nodes = request.getfixturevalue("two_nodes")
    spawned, torchrun = weights(run / "checkpoints" / "last.ckpt"), nodes.rank_state(0)["state"]
    assert spawned.keys() == torchrun.keys()
    for key, value in spawned.items():
        torch.testing.assert_close(value, torchrun[key], rtol=0, atol=1e-5, msg=key)
    assert metrics["val/mpjpe_mm"] == pytest.approx(nodes.metrics["val/mpjpe_mm"], rel=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize(
    "who, expected_exit",
    [("the launching process", 0), ("one rank", 0), ("the whole session (Ctrl-C)", 130)],
)
def test_trainer_ddp_cpu_stops_on_a_signal_with_a_checkpoint_whoever_gets_it(
    commands, tmp_path, who, expected_exit
):
    """`trainer=ddp_cpu` (ddp_spawn) stopped by SIGTERM to the launching process only (`kill`,
    `timeout`), to one spawned rank, or Ctrl-C to every process: the ranks stop together after
    a step with last.ckpt written, the launching process records that step ("interrupted") and
    says how to continue, and no process is left. (Lightning's launcher died at once on the
    first, waited forever on the second, and recorded a step the ranks had not saved yet on
    the third.)"""
    probe_dir, cwd = tmp_path / "probe", tmp_path / "cwd"
    args = [*TINY, "trainer=ddp_cpu", "trainer.max_steps=2000", "trainer.val_check_interval=2000",
            "callbacks.checkpoint.every_n_train_steps=5000"]  # fmt: skip
    signals = {"signal_rank": 1, "signal_step": 3, "signal_name": "SIGTERM"} if who == "one rank" else {}
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p),
    }
    proc = commands.popen("motion-rvq-train", *args, probe(probe_dir, **signals), cwd=cwd, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + HANG_GUARD_S
        pid_files = [probe_dir / f"rank{r}.pid" for r in (0, 1)]
        while not all(p.is_file() and p.read_text().strip() for p in pid_files):  # both ranks training
            assert proc.poll() is None and time.monotonic() < deadline, "the ranks did not start training"
            time.sleep(0.05)
        ranks = [int(p.read_text()) for p in pid_files]
        if who == "the launching process":
            proc.send_signal(signal.SIGTERM)
        elif who.startswith("the whole session"):
            os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == expected_exit, err[-3000:]
    run = next((cwd / "outputs").glob("*/*"))
    metrics = json.loads((run / "metrics.json").read_text())
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"]
    assert metrics["status"] == "interrupted" and 0 < metrics["step"] == saved < 2000
    assert "train/loss" in metrics  # the ranks' latest figures came back with their step
    assert f"at step {saved}; checkpoint written; continue with: motion-rvq-train resume={run}" in err
    for pid in ranks:  # each rank has ended
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    if who == "one rank":
        assert saved == 5  # it stopped at the end of step 4; the other rank agreed on it one step later
