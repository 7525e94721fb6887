"""`motion-rvq-prepare SRC OUT`: BVH files and joint arrays under SRC to a HumanML3D-layout dataset in OUT.

```
motion-rvq-prepare mocap/ data/mine                      # every .bvh/.npy/.npz under mocap/
motion-rvq-train data=humanml3d data.data_dir=data/mine
motion-rvq-prepare mocap/ data/mine_kit --skeleton kit21 # KIT-ML style: then data=kit
```

What each option does: `--help`; how files become motions: `datamodules/prepare.py` and
`datamodules/mocap.py`; the joint-map presets and YAML maps: `datamodules/joint_maps.py`.
Imports no torch. Exit 0 when OUT is complete, 1 with one line on stderr otherwise.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from datamodules.joint_maps import PRESETS
from datamodules.mocap import UNITS
from datamodules.npy import MotionDataError
from datamodules.prepare import PrepareOptions, PrepareResult, prepare

PROG = "motion-rvq-prepare"


def _shares(text: str) -> tuple[float, float, float]:
    try:
        shares = tuple(float(x) for x in text.split(","))
    except ValueError:
        shares = ()
    if len(shares) != 3:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected three numbers train,val,test such as 0.8,0.1,0.1"
        )
    return shares  # type: ignore[return-value]


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise argparse.ArgumentTypeError(f"{text!r}: expected joint names separated by commas")
    return names


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Prepare every .bvh, .npy and .npz file of joint positions under SRC as a HumanML3D-layout "
        "dataset in OUT (new_joint_vecs/, new_joints/, train/val/test.txt, Mean.npy, Std.npy, index.json), "
        "then: motion-rvq-train data=humanml3d data.data_dir=OUT.",
    )
    p.add_argument(
        "src", type=Path, metavar="SRC", help="directory searched recursively for .bvh/.npy/.npz files"
    )
    p.add_argument(
        "out", type=Path, metavar="OUT", help="the dataset directory (new, empty, or prepared before)"
    )
    g = p.add_argument_group("motions")
    g.add_argument("--fps", type=float, default=None, help="output frame rate (default 20; 12.5 with kit21)")
    g.add_argument(
        "--max-length", type=int, default=196, help="longest motion in frames; longer files are cut (196)"
    )
    g.add_argument("--min-length", type=int, default=40, help="shorter files and pieces are skipped (40)")
    g.add_argument("--overlap", type=int, default=0, help="frames shared by consecutive pieces of a file (0)")
    g.add_argument(
        "--skeleton",
        choices=("smpl22", "kit21"),
        default="smpl22",
        help="smpl22 (263 dims) or kit21 (251, mm)",
    )
    g = p.add_argument_group("reading")
    g.add_argument(
        "--joint-map",
        default="auto",
        metavar="MAP",
        help=f"auto (default), a preset ({', '.join(PRESETS)}) or a YAML file of smpl_joint: rig_joint "
        "or smpl_joint: {between: [rig_a, rig_b], at: 0.5}",
    )
    g.add_argument(
        "--units",
        choices=("auto", *UNITS),
        default="auto",
        help="file units (default: from the body's height)",
    )
    g.add_argument("--up", choices=("auto", "y", "z"), default="auto", help="up axis (default: detected)")
    g.add_argument(
        "--source-fps", type=float, default=None, help="frame rate of arrays without an 'fps' entry"
    )
    g.add_argument(
        "--joint-names",
        type=_names,
        default=None,
        metavar="A,B,...",
        help="joint names of arrays without them",
    )
    g.add_argument(
        "--on-bad-file",
        choices=("error", "skip"),
        default="error",
        help="error (default): stop at the first bad file, write nothing; skip: prepare the others, list the bad",
    )
    g = p.add_argument_group("splits")
    g.add_argument(
        "--split", type=_shares, default=(0.8, 0.1, 0.1), help="train,val,test shares (0.8,0.1,0.1)"
    )
    g.add_argument("--seed", type=int, default=0, help="seed of the split (0)")
    g.add_argument(
        "--split-dir",
        type=Path,
        default=None,
        help="a directory with train.txt, val.txt, test.txt: your split",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar and only the summary's last line")
    return p


def options_from(args: argparse.Namespace) -> PrepareOptions:
    return PrepareOptions(
        fps=args.fps,
        max_length=args.max_length,
        min_length=args.min_length,
        overlap=args.overlap,
        split=args.split,
        split_dir=None if args.split_dir is None else str(args.split_dir),
        seed=args.seed,
        skeleton=args.skeleton,
        joint_map=args.joint_map,
        joint_names=args.joint_names,
        source_fps=args.source_fps,
        units=args.units,
        up=args.up,
        on_bad_file=args.on_bad_file,
    )


class FileBar:
    """A rich progress bar over the files on stderr (a terminal only), as the training bar."""

    def __init__(self, enabled: bool) -> None:
        self.progress, self.task = None, None
        if not enabled:
            return
        from rich.console import Console

        console = Console(stderr=True)
        if not console.is_terminal:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            TextColumn("[bold]prepare"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[file]}"),
            console=console,
            refresh_per_second=4,
        )

    def __enter__(self) -> FileBar:
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def __call__(self, done: int, total: int, current: str) -> None:
        if self.progress is None:
            return
        if self.task is None:
            self.task = self.progress.add_task("prepare", total=total, file="")
        self.progress.update(self.task, completed=done, file=current)


SPLIT_ORDER = ("train", "val", "test")


def summary_lines(result: PrepareResult, train_command: str) -> list[str]:
    """The closing summary: files, frames, seconds, pieces, skipped with reasons, time, next command."""
    index, s = result.index, result.index["summary"]
    fps = index["fps"]
    splits = ", ".join(
        f"{k} {s['splits'][k]['pieces']} ({_count(s['splits'][k]['files'], 'file')})" for k in SPLIT_ORDER
    )
    lines = []
    if result.cached:
        lines.append(f"{result.out} is up to date: prepared before from the same files with the same options")
    lines += [
        f"files: {s['files']} found, {s['prepared']} prepared, {s['skipped']} skipped",
        f"read: {s['source_frames']} frames, {s['source_seconds']:.1f} s of motion",
        f"wrote: {_count(s['pieces'], 'motion')}, {s['frames']} frames at {fps:g} fps ({s['seconds']:.1f} s): {splits}",
    ]
    if s["dropped_tail_frames"]:
        lines.append(f"dropped: {s['dropped_tail_frames']} frames in piece tails shorter than --min-length")
    if index["skipped"]:
        reasons = Counter(_reason_kind(x["reason"]) for x in index["skipped"])
        lines.append("skipped: " + "; ".join(_count(n, kind) for kind, n in reasons.most_common()))
        lines += [f"  {x['path']}: {x['reason']}" for x in index["skipped"][:20]]
        if len(index["skipped"]) > 20:
            lines.append(f"  ... and {len(index['skipped']) - 20} more in {result.out / 'index.json'}")
    lines.append(f"time: {result.seconds:.1f} s; index: {result.out / 'index.json'}")
    if not s["splits"]["val"]["pieces"]:
        lines.append(
            "note: the val split is empty, and motion-rvq-train validates on it: give val a share of "
            "--split (files are split whole) or add files before training on this directory"
        )
    lines.append(f"next: {train_command}")
    return lines


def _reason_kind(reason: str) -> str:
    return "too short" if "fewer than --min-length" in reason else "bad file"


def _count(n: int, noun: str) -> str:
    if noun == "too short":
        return f"{n} too short"
    return f"{n} {noun}{'' if n == 1 else 's'}"


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    options = options_from(args)
    try:
        with FileBar(enabled=not args.quiet) as bar:
            result = prepare(args.src, args.out, options, progress=bar)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {args.out} is as it was (a build is swapped in whole)", file=sys.stderr)
        return 130
    except (MotionDataError, OSError) as error:
        hint = " (--on-bad-file skip prepares the other files)" if options.on_bad_file == "error" else ""
        message = " ".join(str(error).split())
        print(
            f"{PROG}: error: {message}{hint if getattr(error, 'bad_source', None) else ''}", file=sys.stderr
        )
        return 1
    data = "kit" if options.skeleton == "kit21" else "humanml3d"
    fps = (
        ""
        if result.index["fps"] == {"humanml3d": 20.0, "kit": 12.5}[data]
        else f" data.fps={result.index['fps']:g}"
    )
    command = f"motion-rvq-train data={data} data.data_dir={result.out}{fps}"
    lines = summary_lines(result, command)
    print("\n".join(lines[-1:] if args.quiet else lines))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
