"""Shared test fixtures: seeds, the session's data directory, the console scripts as a user runs
them, the tiny training overrides, config composition and the tiny runs that several modules
read (trained once per session: tests/shared_runs.py).

Data: every test runs with MOTION_RVQ_DATA_DIR set to one directory under pytest's temporary
directory for the session (built data is shared by the session's tests, since building the demo
costs about 1.5 s, but never by two sessions, and nothing goes to ~/.cache).
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from cores import worker_cores
from shared_runs import smoke_run, smoke_sweep  # noqa: F401 (fixtures: pytest finds them here)

MAX_WORKERS = 8  # more workers would mostly repeat the session's shared runs (smoke_run, data_cache)

# The suite runs in pytest-xdist workers (pyproject's addopts: `-n auto --dist loadfile`). Each
# worker, and every command it starts, gets its share of the cores: two workers of two threads
# each on two cores spend their time waiting on each other (16 min against 10 on 2 cores).
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    os.environ["OMP_NUM_THREADS"] = str(worker_cores())
    torch.set_num_threads(worker_cores())


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """`-n auto`: one worker per core this process may run on (its affinity, not the machine's
    count), at most MAX_WORKERS."""
    return max(1, min(len(os.sched_getaffinity(0)), MAX_WORKERS))


REPO = Path(__file__).resolve().parent.parent

# Overrides for a real but tiny training on the synthetic data, shared by the command tests:
# no validation pictures, no train-split figure and no model summary, which no test of a
# tiny_training run reads (the smoke run, tests/shared_runs.py, has the pictures and the figure).
TINY_TRAINING = [
    "data=synthetic",
    "model.latent_dim=32",
    "model.hidden_dim=64",
    "model.num_embeddings=32",
    "data.batch_size=16",
    "callbacks.progress_bar=none",
    "callbacks.num_render_motions=0",
    "eval_train_split=false",
    "trainer.enable_model_summary=false",
]


@pytest.fixture(autouse=True)
def _seed_everything():
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session", autouse=True)
def data_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's MOTION_RVQ_DATA_DIR (set for every test and every command it runs)."""
    path = tmp_path_factory.mktemp("motion-rvq-data")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MOTION_RVQ_DATA_DIR", str(path))
        yield path


@pytest.fixture(scope="session")
def tiny_training() -> list[str]:
    """Overrides for a real but tiny training on the synthetic data (a fresh list each use)."""
    return list(TINY_TRAINING)


@pytest.fixture
def fit_with_callback(tmp_path, compose, tiny_training) -> Callable[..., dict]:
    """fit_with_callback("module.Class", *overrides): the real run_training, in this process, of a
    tiny training with that callback added (cfg.callbacks.extra), its scalars read every 5 steps
    and no validation before the end; its metrics."""

    def fit(callback: str, *overrides: str) -> dict:
        from omegaconf import OmegaConf

        from motion_rvq.training.fit import run_training

        cfg = compose(
            "train", *tiny_training, "trainer.log_every_n_steps=5", "trainer.val_check_interval=1000",
            *overrides, outside_run=True,
        )  # fmt: skip
        OmegaConf.set_struct(cfg, False)
        cfg.callbacks.extra = [{"_target_": callback}]
        return run_training(cfg, tmp_path)

    return fit


@pytest.fixture(scope="session")
def smooth_motion() -> Callable[..., torch.Tensor]:
    """smooth_motion(batch, dim, frames, seed=0): smooth test motion (B, D, N), a few sinusoids each."""

    def make(batch: int, dim: int, frames: int, seed: int = 0) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        t = torch.arange(frames, dtype=torch.float32)
        freq = torch.rand(batch, dim, 3, generator=g) * 0.3 + 0.02
        phase = torch.rand(batch, dim, 3, generator=g) * 6.28
        amp = torch.randn(batch, dim, 3, generator=g)
        return (amp[..., None] * torch.sin(freq[..., None] * t + phase[..., None])).sum(2)

    return make


@pytest.fixture(scope="session")
def wave_motion() -> Callable[..., torch.Tensor]:
    """wave_motion(batch, dim, frames, seed=0): learnable motion (B, D, N), one travelling wave."""

    def make(batch: int, dim: int, frames: int, seed: int = 0) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        t = torch.arange(frames, dtype=torch.float32)
        phase = torch.rand(batch, 1, 1, generator=g) * 6.28
        speed = torch.rand(batch, 1, 1, generator=g) * 0.2 + 0.1
        harmonic = torch.linspace(0.5, 1.5, dim)[None, :, None]
        return torch.sin(speed * harmonic * t + phase * harmonic)

    return make


# ------------------------------------------------------------------------- the commands
def console_script(name: str) -> str:
    """The installed console script `name` (beside this interpreter, else on PATH)."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        raise AssertionError(f"{name} is not installed: run `pip install -e .` in {REPO}")
    return found


@dataclass
class Ran:
    """A finished command: its process and the directory it ran in."""

    proc: subprocess.CompletedProcess
    cwd: Path

    @property
    def returncode(self) -> int:
        return self.proc.returncode

    @property
    def stdout(self) -> str:
        return self.proc.stdout

    @property
    def stderr(self) -> str:
        return self.proc.stderr

    @property
    def run_dir(self) -> Path:
        """The one Hydra run directory the command made under `cwd` (outputs/.../<time>)."""
        found = sorted(p.parent for p in (self.cwd / "outputs").glob("**/.hydra"))
        if len(found) != 1:
            raise AssertionError(f"expected one run directory under {self.cwd / 'outputs'}, found {found}")
        return found[0]


def checked(ran: Ran, command: str, args, check: bool) -> Ran:
    """`ran`; with `check`, a non-zero exit fails with the end of its stderr."""
    if check and ran.returncode != 0:
        raise AssertionError(f"{command} {' '.join(args)} failed ({ran.returncode}):\n{ran.stderr[-3000:]}")
    return ran


class Commands:
    """The project's commands run as a user types them: `motion-rvq-train ARGS` from an empty
    working directory (a fresh one under the session's tmp dir unless `cwd` is given), with no
    run-directory override, the data in the session's MOTION_RVQ_DATA_DIR."""

    def __init__(self, factory: pytest.TempPathFactory) -> None:
        self._factory = factory

    def fresh_dir(self) -> Path:
        return self._factory.mktemp("cwd")

    def argv(self, command: str, *args: str) -> list[str]:
        return [console_script(command), *map(str, args)]

    def __call__(
        self,
        command: str,
        *args: str,
        cwd: Path | None = None,
        check: bool = True,
        timeout: float = 600,
        env: dict[str, str] | None = None,
    ) -> Ran:
        """Run `command ARGS` to the end; with `check`, a non-zero exit fails with its stderr.
        `timeout` is a hang guard, not a figure."""
        cwd = cwd if cwd is not None else self.fresh_dir()
        cwd.mkdir(parents=True, exist_ok=True)
        proc = subprocess.run(
            self.argv(command, *args),
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=cwd,
            env={**os.environ, **(env or {})},
        )
        return checked(Ran(proc, cwd), command, args, check)

    def together(
        self, *calls: tuple[str, ...], check: bool = True, timeout: float = 600, env: dict | None = None
    ) -> list[Ran]:
        """Run each call, `(command, *args)`, as `__call__` does (from a fresh empty directory
        of its own), all at once, and return them in order once every one has ended. For commands
        that do not depend on one another: on 2 cores their starts (the imports, most of a short
        command's time) overlap, and each computes what it would alone."""
        started = []
        try:
            for command, *args in calls:
                cwd, out, err = self.fresh_dir(), tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
                proc = self.popen(command, *args, cwd=cwd, stdout=out, stderr=err, text=True,
                                  env={**os.environ, **(env or {})})  # fmt: skip
                started.append((command, args, cwd, proc, out, err))
            deadline, ran = time.monotonic() + timeout, []
            for command, args, cwd, proc, out, err in started:
                proc.wait(timeout=max(deadline - time.monotonic(), 1))
                out.seek(0), err.seek(0)
                done = subprocess.CompletedProcess(proc.args, proc.returncode, out.read(), err.read())
                ran.append(checked(Ran(done, cwd), command, args, check))
            return ran
        finally:
            for _, _, _, proc, out, err in started:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
                out.close(), err.close()

    def popen(self, command: str, *args: str, cwd: Path, **kwargs) -> subprocess.Popen:
        """Start `command ARGS` in `cwd` and return at once (for signals and kills)."""
        cwd.mkdir(parents=True, exist_ok=True)
        return subprocess.Popen(self.argv(command, *args), cwd=cwd, **kwargs)

    def kill_when(self, command: str, *args: str, cwd: Path, ready: Callable[[], bool], what: str) -> None:
        """Run `command ARGS` in `cwd` in a session of its own until `ready()` holds, then SIGKILL
        the whole session (the command and every process it started). Fails if the command ends
        first, or after 300 s (a hang guard, not a figure); `what` says what `ready` waits for."""
        proc = self.popen(command, *args, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          start_new_session=True)  # fmt: skip
        deadline = time.time() + 300
        try:
            while not ready():
                assert time.time() < deadline and proc.poll() is None, f"{command} ended before {what}"
                time.sleep(0.05)
        finally:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="session")
def commands(tmp_path_factory: pytest.TempPathFactory) -> Commands:
    return Commands(tmp_path_factory)


@pytest.fixture(scope="session")
def compose() -> Callable:
    """compose(config_name, *overrides, outside_run=False): a real config of conf/, composed
    as the command would. outside_run: fill the ${hydra:...} paths that only a Hydra run sets."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from motion_rvq.cli.common import CONFIG_DIR

    def composed(config_name: str, *overrides: str, outside_run: bool = False):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = hydra_compose(config_name=config_name, overrides=list(overrides))
        GlobalHydra.instance().clear()
        if outside_run:
            cfg.paths.root_dir = str(REPO)
            cfg.paths.output_dir = "unused"
        return cfg

    return composed
