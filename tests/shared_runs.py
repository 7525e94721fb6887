"""Tiny trainings shared by the session's tests (fixtures that tests/conftest.py makes visible).

Each is a real `motion-rvq-train` run from an empty directory, trained once per session on
first use and then handed to every test that only needs a finished tiny run. The runs are
read-only: a test that writes into one (a resume, a summary, a corrupted checkpoint) works on
`copy_run`'s copy.

  smoke_run    `motion-rvq-train debug=smoke callbacks.num_render_motions=1
               trainer.max_steps=7 callbacks.progress_bar=rich`: validations after steps 5 and 7
               (5 is debug=smoke's interval, 7 the last step), checkpoints/last.ckpt (step 7),
               previous.ckpt (step 5) and one best-step*.ckpt
  smoke_sweep  `motion-rvq-train -m debug=smoke callbacks.num_render_motions=1
               callbacks.progress_bar=none trainer.max_steps=3 model.num_quantizers=1,2`: two
               jobs that end before their first scheduled validation
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

SMOKE = ["debug=smoke", "callbacks.num_render_motions=1"]
SMOKE_RUN = [*SMOKE, "trainer.max_steps=7", "callbacks.progress_bar=rich"]
SMOKE_EVERY = 5  # debug=smoke's validation and checkpoint interval: previous.ckpt is at this step
SMOKE_SWEEP = ["-m", *SMOKE, "callbacks.progress_bar=none", "trainer.max_steps=3", "model.num_quantizers=1,2"]


@pytest.fixture(scope="session")
def smoke_run(commands):
    """(the finished command, its run directory) of SMOKE_RUN: read it, never write into it."""
    ran = commands("motion-rvq-train", *SMOKE_RUN)
    return ran, ran.run_dir


@pytest.fixture(scope="session")
def smoke_sweep(commands):
    """(the finished command, its sweep directory: jobs 0 and 1) of SMOKE_SWEEP: read it, never
    write into it."""
    ran = commands("motion-rvq-train", *SMOKE_SWEEP)
    (sweep_dir,) = (ran.cwd / "multirun").glob("*/*")
    return ran, sweep_dir


def copy_run(source: Path, dest: Path) -> Path:
    """A copy of the run or sweep directory `source` at `dest`, its saved configs naming `dest`
    wherever they named `source` (so a resume of the copy writes only into the copy)."""
    shutil.copytree(source, dest)
    for path in dest.rglob("*.yaml"):
        text = path.read_text()
        if str(source) in text:
            path.write_text(text.replace(str(source), str(dest)))
    return dest
