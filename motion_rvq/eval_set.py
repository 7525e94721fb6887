"""The motions that the text-to-motion evaluation loaders evaluate, for FID and Diversity.

MoMask's and T2M-GPT's test loader keeps a motion when `min_length <= T < 200` (HumanML3D 40,
KIT-ML 24: the datamodule's own filters), and, where the motion's `texts/<name>.txt` gives a caption
with start and end tags (`caption#tokens#start#end`, seconds), the tagged sub-clip as an entry of its
own, `[int(start * 20), int(end * 20))` (20 even for KIT-ML's 12.5 fps, as those loaders do), under
the same length filter. The whole motion is an entry only when at least one of its captions is
untagged (both tags 0 or nan). Without a texts/ directory every motion is one entry.

A motion with NaN or Inf is left out by name (`EvalSet.skipped`): one would turn FID into NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TEXTS_DIR = "texts"
TAG_FPS = 20  # the loaders convert caption tags (seconds) to frames at 20 fps, whatever the data's rate
LONGEST = 200  # a motion or clip is kept when shorter than this


@dataclass
class EvalSet:
    """Raw (T_i, D) motions with their names; a clip is named `<motion>#<start>-<stop>`."""

    names: list[str]
    motions: list[np.ndarray]
    skipped: list[str] = field(default_factory=list)  # non-finite motions, left out
    num_clips: int = 0  # entries that are tagged sub-clips


def _tag(word: str) -> float:
    value = float(word)
    return 0.0 if math.isnan(value) else value


def caption_tags(text_file: Path) -> list[tuple[float, float]]:
    """(start, end) seconds of each caption line of a HumanML3D texts/ file; (0, 0) = the whole motion."""
    tags = []
    for number, line in enumerate(text_file.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split("#")
        if len(parts) < 4:
            raise ValueError(
                f"{text_file}, line {number}: expected 'caption#tokens#start#end', got {line[:80]!r}"
            )
        try:
            tags.append((_tag(parts[2]), _tag(parts[3])))
        except ValueError:
            raise ValueError(
                f"{text_file}, line {number}: the start and end tags {parts[2]!r}, {parts[3]!r} "
                "are not numbers (seconds)"
            ) from None
    return tags


def eval_set(
    names: list[str], motions: list[np.ndarray], min_length: int, texts_dir: Path | None = None
) -> EvalSet:
    """The loaders' entries of a split (see the module docstring).

    `names`, `motions`: the split's motions, already length-filtered as the datamodule does; their
    caption files are read from `texts_dir` when it is a directory.
    """
    out = EvalSet([], [])
    use_texts = texts_dir is not None and Path(texts_dir).is_dir()
    for name, motion in zip(names, motions, strict=True):
        if not np.isfinite(motion).all():
            out.skipped.append(name)
            continue
        text_file = Path(texts_dir) / f"{name}.txt" if use_texts else None
        if text_file is None or not text_file.is_file():
            out.names.append(name)
            out.motions.append(motion)
            continue
        whole = False
        for start, end in caption_tags(text_file):
            if start == 0.0 and end == 0.0:
                whole = True
                continue
            a, b = int(start * TAG_FPS), int(end * TAG_FPS)
            clip = motion[a:b]
            if min_length <= len(clip) < LONGEST:
                out.names.append(f"{name}#{a}-{b}")
                out.motions.append(clip)
                out.num_clips += 1
        if whole:
            out.names.append(name)
            out.motions.append(motion)
    return out
