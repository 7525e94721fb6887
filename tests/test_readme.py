"""README.md's commands, run as a newcomer types them.

Every command of the README's ```bash blocks and every ```python block runs in README order,
each from a fresh empty working directory, with HOME a fresh directory too (so
`~/.cache/motion-rvq` is the test's own). The only changes made to a command: a training-step
cap (`trainer.max_steps=K`, see CAPS), and the placeholders filled in:

  <run dir>            the run directory of the latest single `motion-rvq-train` run
  <sweep dir>          the sweep directory of the latest `motion-rvq-train -m` run
  /path/to/HumanML3D   a generated directory of HumanML3D's layout (synthetic motion)
  /path/to/mocap       the BVH files of the README's worked example
  /path/to/checkpoints the user's downloaded T2M evaluator, from MOTION_RVQ_T2M_EVALUATOR (the
                       commands that need it say [needs: evaluator]; tests/test_fid_protocol.py
                       runs them on an evaluator of the same format with random weights)

The set-up steps (`python3 -m venv`, `. .venv/bin/activate`, `pip install`) are what .ci/run
does before the suite runs; the test runs the rest of their line. A command marked
`[needs: X]` in its comment (tests/readme_commands.py: NEEDS) runs where X is present and is
skipped with its reason elsewhere. Any other command, or a placeholder, that this file does not
know fails the test: teach it here or mark the command in the README.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from readme_commands import NEEDS, Snippet, snippets

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
SETUP_STEPS = ("python3 -m venv", ". .venv/bin/activate", "pip install")
TRAIN = ("motion-rvq-train", "python -m motion_rvq.train")
KNOWN = (
    *TRAIN,
    "motion-rvq-eval",
    "motion-rvq-tokenize",
    "motion-rvq-summarize",
    "motion-rvq-render",
    "motion-rvq-prepare",
    "python -m motion_rvq.",
)
# trainer.max_steps for a training command; a resume continues past the first cap
CAPS = {"train": 1, "resume": 2}
PLACEHOLDER = re.compile(r"<[a-z][a-z ]*>|/path/to/[A-Za-z0-9_-]+")
TIMEOUT = 900  # a hang guard, not a figure
EVALUATOR_ENV = "MOTION_RVQ_T2M_EVALUATOR"  # the user's downloaded evaluator checkpoints/ folder

SNIPPETS = snippets()


def _available(need: str) -> bool:
    if need == "gpu":
        return torch.cuda.is_available()
    if need == "gpus":
        return torch.cuda.device_count() > 1
    if need == "slurm":
        return shutil.which("sbatch") is not None
    if need == "ffmpeg":
        return shutil.which("ffmpeg") is not None
    if need == "evaluator":  # a downloaded checkpoints/ folder (tests/test_fid_protocol.py runs a random one)
        return Path(os.environ.get(EVALUATOR_ENV, "/nonexistent")).is_dir()
    return False  # nodes: never on one machine


class Readme:
    """What the commands run so far left behind, for the placeholders of the next ones."""

    def __init__(self, root: Path, humanml3d: Path, mocap: Path) -> None:
        self.root = root
        self.home = root / "home"
        self.home.mkdir()
        self.places = {"/path/to/HumanML3D": str(humanml3d), "/path/to/mocap": str(mocap)}
        if EVALUATOR_ENV in os.environ:
            self.places["/path/to/checkpoints"] = os.environ[EVALUATOR_ENV]
        self.seen: set[str] = set()
        self.ran_in: dict[str, Path] = {}  # README command -> the directory it ran in
        self.count = 0
        self.env = {k: v for k, v in os.environ.items() if k not in ("MOTION_RVQ_DATA_DIR", "XDG_CACHE_HOME")}
        self.env.update(HOME=str(self.home), PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")

    def fresh_dir(self) -> Path:
        self.count += 1
        path = self.root / f"cwd{self.count:02d}"
        path.mkdir()
        return path

    def fill(self, text: str, where: str) -> str:
        def value(match: re.Match) -> str:
            name = match.group(0)
            if name not in self.places:
                known = ", ".join(sorted(self.places)) or "none yet"
                pytest.fail(
                    f"{where}: placeholder {name} is not known to tests/test_readme.py (known now: {known})"
                )
            return self.places[name]

        return PLACEHOLDER.sub(value, text)

    def run(self, argv: list[str], cwd: Path, label: str) -> subprocess.CompletedProcess:
        done = subprocess.run(
            argv,
            cwd=cwd,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=TIMEOUT,
            stdin=subprocess.DEVNULL,
        )
        if done.returncode != 0:
            tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-25:])
            pytest.fail(f"{label} exited {done.returncode} (ran: {shlex.join(argv)}):\n{tail}")
        return done

    def learn(self, cwd: Path, output: str) -> None:
        """Record the run and sweep directories that a command wrote under `cwd`."""
        runs = re.findall(r"^\s+checkpoints:\s+(\S+)/checkpoints\s*$", output, re.M)
        if runs:
            self.places["<run dir>"] = str((cwd / runs[-1]).resolve())
        sweeps = sorted(cwd.glob("**/multirun.yaml"), key=lambda p: p.stat().st_mtime)
        if sweeps:
            self.places["<sweep dir>"] = str(sweeps[-1].parent)
        for metrics in cwd.glob("**/metrics.json"):
            status = json.loads(metrics.read_text()).get("status")
            assert status == "completed", f"{metrics} says {status!r} after a README command that exited 0"


def _capped(part: str) -> str:
    """A training command with its step cap (any trainer.max_steps it names replaced)."""
    if not part.startswith(TRAIN):
        return part
    words = [w for w in shlex.split(part) if not w.startswith("trainer.max_steps=")]
    cap = CAPS["resume"] if any(w.startswith("resume=") for w in words) else CAPS["train"]
    return shlex.join([*words, f"trainer.max_steps={cap}"])


def command_parts(snippet: Snippet) -> list[str]:
    """The `&&` parts of a command line that the test runs (set-up steps left out); fails on a
    command it does not know."""
    parts = [p.strip() for p in snippet.text.split("&&")]
    run = [p for p in parts if not p.startswith(SETUP_STEPS)]
    for part in run:
        if part.startswith("python -m pytest"):
            continue
        if not part.startswith(KNOWN):
            pytest.fail(
                f"{snippet.label}: tests/test_readme.py does not know how to run `{part}`; "
                f"teach it, or mark the command with one of {', '.join(f'[needs: {n}]' for n in NEEDS)}"
            )
    return run


@pytest.fixture(scope="module")
def readme(tmp_path_factory: pytest.TempPathFactory) -> Readme:
    from test_prepare import write_round_trip_files

    from datamodules.synthetic import build_synthetic_dataset

    root = tmp_path_factory.mktemp("readme")
    humanml3d = build_synthetic_dataset(root / "HumanML3D", num_motions=48, min_frames=64, seed=3)
    write_round_trip_files(root / "mocap")  # the BVH files of the README's worked example
    return Readme(root, humanml3d, root / "mocap")


@pytest.mark.parametrize("snippet", SNIPPETS, ids=[s.label[:70] for s in SNIPPETS])
def test_readme_snippet_runs_as_written(snippet: Snippet, readme: Readme) -> None:
    unknown = [n for n in snippet.needs if n not in NEEDS]
    assert not unknown, f"{snippet.label}: unknown marker [needs: {unknown[0]}]; known: {', '.join(NEEDS)}"
    missing = [n for n in snippet.needs if not _available(n)]
    if missing:
        pytest.skip(f"needs {NEEDS[missing[0]]}: {snippet.text}")
    cwd = readme.fresh_dir()
    if snippet.kind == "python":
        code = readme.fill(snippet.text, snippet.label)
        done = readme.run([sys.executable, "-c", code], cwd, snippet.label)
        readme.learn(cwd, done.stdout)
        return
    if all(p.startswith("python -m pytest") for p in command_parts(snippet)):
        pytest.skip(f"the test suite itself: {snippet.text}")
    line = _line(readme, snippet)
    if line in readme.seen:
        pytest.skip(f"ran above already: {snippet.text}")
    readme.seen.add(line)
    done = readme.run(["bash", "-c", line], cwd, snippet.label)
    readme.learn(cwd, done.stdout + done.stderr)
    readme.ran_in[snippet.text] = cwd


ABLATION = next((s for s in SNIPPETS if "experiment=demo_depth" in s.text), None)


def test_the_readme_ablation_gives_the_same_numbers_twice(readme: Readme) -> None:
    """The ablation's figures in the README are what its command prints: on CPU the same command
    gives the same table (here shortened by the step cap, run a second time from another empty
    directory beside the README run above)."""
    assert ABLATION is not None, "the README lost its ablation command (experiment=demo_depth)"
    first = readme.ran_in.get(ABLATION.text)
    if first is None:  # this test was selected alone
        first = readme.fresh_dir()
        readme.run(["bash", "-c", _line(readme, ABLATION)], first, ABLATION.label)
    second = readme.fresh_dir()
    readme.run(["bash", "-c", _line(readme, ABLATION)], second, ABLATION.label)
    tables = [(d / "multirun/demo_depth/summary.csv").read_text() for d in (first, second)]
    rows = [list(csv.DictReader(io.StringIO(t))) for t in tables]
    assert [r["model.num_quantizers"] for r in rows[0]] == ["1", "2", "4", "6"]
    assert all(r["status"] == "completed" and r["train_split/mpjpe_mm"] for r in rows[0])
    assert [r["bits_per_second"] for r in rows[0]] == ["45.0", "90.0", "180.0", "270.0"]
    assert tables[0] == tables[1]


def _line(readme: Readme, snippet: Snippet) -> str:
    """The shell line the test runs for a README command (the suite itself left out)."""
    parts = [p for p in command_parts(snippet) if not p.startswith("python -m pytest")]
    return "set -e; " + " && ".join(_capped(readme.fill(p, snippet.label)) for p in parts)


def test_readme_commands_are_found() -> None:
    """The parser finds the README's commands (a broken fence would silently test nothing)."""
    bash = [s for s in SNIPPETS if s.kind == "bash"]
    assert len(bash) >= 10 and any(s.kind == "python" for s in SNIPPETS)
    assert bash[0].text.split("&&")[-1].strip() == "motion-rvq-train", (
        "the set-up line must end with the main job"
    )


def test_a_command_the_test_does_not_know_fails(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(
        "# x\n\n```bash\nmotion-rvq-train debug=smoke   # fine\n"
        "  make train \\\n    EPOCHS=3   # [needs: slurm]\nmake train\n```\n"
    )
    found = snippets(readme)
    assert [(s.text, s.needs, s.line) for s in found] == [
        ("motion-rvq-train debug=smoke", [], 4),
        ("make train EPOCHS=3", ["slurm"], 5),
        ("make train", [], 7),
    ]
    assert command_parts(found[0]) == ["motion-rvq-train debug=smoke"]
    with pytest.raises(pytest.fail.Exception, match="does not know how to run `make train`"):
        command_parts(found[2])


def test_training_commands_get_only_a_step_cap() -> None:
    assert _capped("motion-rvq-train data=synthetic trainer.max_steps=200") == (
        "motion-rvq-train data=synthetic trainer.max_steps=1"
    )
    assert _capped("motion-rvq-train resume=/r") == "motion-rvq-train resume=/r trainer.max_steps=2"
    assert _capped("motion-rvq-eval ckpt_path=/p") == "motion-rvq-eval ckpt_path=/p"
