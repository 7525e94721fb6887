"""The commands of README.md as the README test and .ci/run read them.

Every line of a fenced ```bash block is a command (a trailing backslash continues it, a `#`
starts its comment); every fenced ```python block is a program. A command that cannot run on
every machine says so in its comment with a marker, `[needs: slurm]`, that names what it needs
(see NEEDS).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"

# What a marker may name, and what it means.
NEEDS = {
    "gpu": "a CUDA GPU",
    "gpus": "several CUDA GPUs",
    "slurm": "a SLURM cluster (sbatch)",
    "nodes": "several machines",
    "ffmpeg": "ffmpeg on the PATH",
    "evaluator": "the text-to-motion evaluator's weights, downloaded by the user (never shipped), in "
    "MOTION_RVQ_T2M_EVALUATOR",
}
_MARKER = re.compile(r"\[needs:\s*([a-z0-9_-]+)\s*\]")
_FENCE = re.compile(r"^[ \t]*```(\w*)\n(.*?)^[ \t]*```", re.S | re.M)
_FIGURE = re.compile(r"^\s*val/mpjpe_mm:\s+([0-9.]+)", re.M)
_STEPS = re.compile(r"at step (\d+)")


@dataclass(frozen=True)
class Snippet:
    kind: str  # "bash" (one command line) or "python" (one block)
    text: str  # the command without its comment, or the block's code
    comment: str = ""
    line: int = 0  # the README line where it starts

    @property
    def needs(self) -> list[str]:
        return _MARKER.findall(self.comment)

    @property
    def label(self) -> str:
        text = self.text if self.kind == "bash" else self.text.strip().splitlines()[0]
        return f"README:{self.line} {text}"


def _split_comment(line: str) -> tuple[str, str]:
    """(command, comment): the comment starts at the first `#` outside quotes."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1 :].strip()
    return line.rstrip(), ""


def snippets(path: Path = README) -> list[Snippet]:
    """Every bash command line and python block of the README, in order."""
    text = path.read_text()
    found = []
    for block in _FENCE.finditer(text):
        kind, body = block.group(1), block.group(2)
        start = text.count("\n", 0, block.start(2)) + 1
        if kind == "python":
            found.append(Snippet("python", body, line=start))
            continue
        if kind != "bash":
            continue
        pending, first = "", 0
        for offset, raw in enumerate(body.splitlines()):
            command, comment = _split_comment(raw.strip())
            if not pending:
                first = start + offset
            if command.endswith("\\"):
                pending += command[:-1].strip() + " "
                continue
            command = (pending + command).strip()
            pending = ""
            if command:
                found.append(Snippet("bash", command, comment, first))
    return found


def setup_line(path: Path = README) -> str:
    """The first command of the first bash block: install, then the main job."""
    return next(s.text for s in snippets(path) if s.kind == "bash")


def main_job(path: Path = README) -> str:
    """The README's main job: the last `&&` part of the set-up line."""
    return setup_line(path).split("&&")[-1].strip()


def main_job_figure(path: Path = README) -> tuple[float, int]:
    """(val/mpjpe_mm, step) that the README prints for its main job, from the first closing
    lines it shows."""
    text = path.read_text()
    figure, steps = _FIGURE.search(text), _STEPS.search(text)
    if figure is None or steps is None:
        raise ValueError(f"{path}: no `val/mpjpe_mm: N` closing line of the main job found")
    return float(figure.group(1)), int(steps.group(1))
