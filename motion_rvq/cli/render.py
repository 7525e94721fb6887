"""`motion-rvq-render`: a GIF (and an MP4 where ffmpeg exists) of a motion as stick figures.

```
motion-rvq-render --features motion.npy --out walk.gif            # raw (T, 263|251) features
motion-rvq-render --joints joints.npy --out walk.gif              # (T, J, 3) positions, Y up
motion-rvq-render --tokens O/walk.npy --ckpt last.ckpt --out w.gif # decoded through the tokenizer
motion-rvq-render --ckpt last.ckpt --data-dir D --name 000001 --out cmp.gif
                   # D/new_joint_vecs/000001.npy beside the checkpoint's reconstruction
motion-rvq-render --features motion.npy --ckpt last.ckpt --out cmp.gif  # same, any features file
```

Also `python -m motion_rvq.cli.render ...`. One GIF frame per motion frame.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from datamodules.names import name_problem

FEATURE_DIMS = {263: "HumanML3D (smpl22)", 251: "KIT-ML (kit21)"}
JOINT_COUNTS = {22: "smpl22", 21: "kit21"}


class RenderInputError(ValueError):
    """A bad input file or a bad combination of options; the message names the file or flag."""


def load_array(path: Path, flag: str) -> np.ndarray:
    """A .npy file as a finite float array, or a RenderInputError naming `flag` and the file."""
    if not path.is_file():
        raise RenderInputError(f"{flag} {path}: no such file")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise RenderInputError(f"{flag} {path}: not a readable .npy array ({exc})") from None
    if not np.issubdtype(array.dtype, np.number):
        raise RenderInputError(f"{flag} {path}: expected a numeric array, got dtype {array.dtype}")
    return array


def check_features(array: np.ndarray, source: str) -> np.ndarray:
    """(T, D) raw features with D 263 or 251, finite, as float32."""
    if array.ndim != 2 or array.shape[1] not in FEATURE_DIMS or len(array) < 1:
        dims = ", ".join(f"{d} ({name})" for d, name in FEATURE_DIMS.items())
        raise RenderInputError(
            f"{source}: expected (T, D) features with D one of {dims}, got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise RenderInputError(f"{source}: holds NaN or infinite values")
    return array.astype(np.float32)


def check_joints(array: np.ndarray, source: str) -> np.ndarray:
    """(T, J, 3) joint positions with J 22 or 21, finite."""
    if array.ndim != 3 or array.shape[2] != 3 or array.shape[1] not in JOINT_COUNTS or len(array) < 1:
        raise RenderInputError(
            f"{source}: expected (T, J, 3) joint positions with J 22 (smpl22) or 21 (kit21), got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise RenderInputError(f"{source}: holds NaN or infinite values")
    return array.astype(np.float64)


def features_to_joints(features: np.ndarray) -> np.ndarray:
    """Raw features (T, D) -> joints (T, J, 3), the skeleton from D."""
    from motion_rvq.features import recover_joints

    return np.asarray(recover_joints(features))


def _load_tokenizer(ckpt: Path) -> Any:
    if not ckpt.is_file():
        raise RenderInputError(f"--ckpt {ckpt}: no such file")
    from motion_rvq.inference import load_tokenizer  # lazy: torch and the model only when needed

    try:
        return load_tokenizer(ckpt)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise RenderInputError(f"--ckpt {ckpt}: cannot load a tokenizer from it ({exc})") from None


def _tokenizer_fps(tokenizer: Any) -> float | None:
    fps = getattr(tokenizer, "fps", None)
    if fps is None:
        fps = (getattr(tokenizer, "config", None) or {}).get("fps")
    return float(fps) if fps else None


def _to_numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def gather_motions(args: argparse.Namespace) -> tuple[list[np.ndarray], list[str], float | None]:
    """The motions (T, J, 3) to draw, their titles, and the fps the checkpoint suggests (or None)."""
    sources = [flag for flag in ("features", "joints", "tokens") if getattr(args, flag) is not None]
    from_data = args.data_dir is not None or args.name is not None
    if from_data:
        if args.data_dir is None or args.name is None:
            raise RenderInputError("--data-dir and --name go together (the motion D/new_joint_vecs/NAME.npy)")
        sources.append("data-dir")
    if len(sources) != 1:
        raise RenderInputError(
            "give exactly one motion: --features F.npy, --joints F.npy, --tokens T.npy (with --ckpt), "
            f"or --ckpt P --data-dir D --name NAME; got {len(sources)}: {sources or 'none'}"
        )
    source = sources[0]
    if source == "joints":
        if args.ckpt is not None:
            raise RenderInputError("--joints cannot be reconstructed by --ckpt: give --features instead")
        return (
            [check_joints(load_array(args.joints, "--joints"), f"--joints {args.joints}")],
            ["motion"],
            None,
        )
    if source == "tokens":
        if args.ckpt is None:
            raise RenderInputError("--tokens needs --ckpt (the tokenizer that decodes them)")
        tokens = load_array(args.tokens, "--tokens")
        if tokens.ndim == 1:
            tokens = tokens[None]
        if tokens.ndim != 2 or not np.issubdtype(tokens.dtype, np.integer) or tokens.size == 0:
            raise RenderInputError(
                f"--tokens {args.tokens}: expected integer tokens (num_quantizers, n), got {tokens.dtype} {tokens.shape}"
            )
        if (tokens < 0).any():
            raise RenderInputError(f"--tokens {args.tokens}: holds negative (padding) tokens")
        tokenizer = _load_tokenizer(args.ckpt)
        try:
            features = _to_numpy(tokenizer.decode(tokens.astype(np.int64)))
        except (ValueError, IndexError, RuntimeError) as exc:
            raise RenderInputError(
                f"--tokens {args.tokens}: cannot be decoded by --ckpt {args.ckpt} ({exc})"
            ) from None
        if args.length is not None:  # the motion's frames (index.json's lengths): the rest is padding
            if not 1 <= args.length <= len(features):
                raise RenderInputError(
                    f"--length {args.length}: expected 1..{len(features)} (the frames these tokens decode to)"
                )
            features = features[: args.length]
        joints = features_to_joints(check_features(features, f"decoded --tokens {args.tokens}"))
        return [joints], [f"decoded ({tokens.shape[0]} layers)"], _tokenizer_fps(tokenizer)
    if source == "features":
        path, label = args.features, f"--features {args.features}"
        features = check_features(load_array(path, "--features"), label)
    else:
        problem = name_problem(args.name)
        if problem is not None:
            raise RenderInputError(
                f"--name {args.name!r}: not a plain motion name ({problem}): expected the name of a file in "
                "DATA_DIR/new_joint_vecs/ such as 000001, never a path; nothing was read"
            )
        path = Path(args.data_dir) / "new_joint_vecs" / f"{args.name}.npy"
        label = f"--data-dir/--name motion {path}"
        if not Path(args.data_dir).is_dir():
            raise RenderInputError(f"--data-dir {args.data_dir}: no such directory")
        if not path.is_file():
            raise RenderInputError(f"--name {args.name}: no motion {path}")
        features = check_features(load_array(path, "--name"), label)
        if args.ckpt is None:
            raise RenderInputError(
                "--data-dir/--name needs --ckpt (to show the motion beside its reconstruction)"
            )
    if args.ckpt is None:
        return [features_to_joints(features)], ["motion"], None
    tokenizer = _load_tokenizer(args.ckpt)
    try:
        recon = _to_numpy(tokenizer.reconstruct(features))[: len(features)]
    except (ValueError, RuntimeError) as exc:
        raise RenderInputError(f"{label}: cannot be reconstructed by --ckpt {args.ckpt} ({exc})") from None
    recon = check_features(recon, f"reconstruction by --ckpt {args.ckpt}")
    return (
        [features_to_joints(features), features_to_joints(recon)],
        ["ground truth", "reconstruction"],
        _tokenizer_fps(tokenizer),
    )


def build_parser() -> argparse.ArgumentParser:
    """The command's options."""
    parser = argparse.ArgumentParser(
        prog="motion-rvq-render",
        description="Render a motion (or ground truth beside its reconstruction) as a stick-figure GIF/MP4.",
    )
    parser.add_argument("--features", type=Path, help="raw (T, D) features .npy, D 263 or 251")
    parser.add_argument("--joints", type=Path, help="(T, J, 3) joint positions .npy, Y up")
    parser.add_argument("--tokens", type=Path, help="(num_quantizers, n) tokens .npy of motion-rvq-tokenize")
    parser.add_argument("--ckpt", type=Path, help="a motion-rvq-train checkpoint (decode / reconstruct)")
    parser.add_argument(
        "--length",
        type=int,
        help="with --tokens: the motion's frames (index.json's lengths; default all decoded)",
    )
    parser.add_argument("--data-dir", type=Path, help="a dataset directory (with --name)")
    parser.add_argument("--name", help="a motion name in DATA_DIR/new_joint_vecs/")
    parser.add_argument("--out", type=Path, required=True, help="output .gif (an .mp4 is written beside it)")
    parser.add_argument(
        "--fps", type=float, default=None, help="frames per second (default: the checkpoint's, else 20)"
    )
    parser.add_argument("--overlay", action="store_true", help="ground truth and reconstruction in one panel")
    parser.add_argument(
        "--fixed", action="store_true", help="fixed bounds instead of a camera following the root"
    )
    parser.add_argument("--no-mp4", action="store_true", help="write only the GIF")
    return parser


def check_out(out: Path) -> None:
    """RenderInputError, before anything is rendered, where `--out` cannot be written: it (or its
    .mp4 beside it) is a directory, or a folder above it is a file."""
    for path in (out.with_suffix(".gif"), out.with_suffix(".mp4")):
        if path.is_dir():
            raise RenderInputError(f"--out {out}: {path} is a directory; expected a .gif file path")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise RenderInputError(f"--out {out}: {parent} is a file, not a folder")
            break


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: 0 when the GIF was written, 2 on a bad input (one line on stderr)."""
    args = build_parser().parse_args(argv)
    try:
        if args.out.suffix.lower() not in (".gif", ".mp4"):
            raise RenderInputError(f"--out {args.out}: expected a .gif path")
        check_out(args.out)
        if args.fps is not None and not args.fps > 0:
            raise RenderInputError(f"--fps {args.fps}: must be positive")
        motions, titles, ckpt_fps = gather_motions(args)
    except RenderInputError as exc:
        print(f"motion-rvq-render: error: {exc}", file=sys.stderr)
        return 2
    from motion_rvq.render import animate_motions

    fps = args.fps or ckpt_fps or 20.0
    want_mp4 = not args.no_mp4 and shutil.which("ffmpeg") is not None
    written = animate_motions(
        motions, args.out, fps=fps, titles=titles, overlay=args.overlay, follow=not args.fixed, mp4=want_mp4
    )
    frames = max(len(m) for m in motions)
    for path in written:
        print(f"wrote {path} ({frames} frames at {fps:g} fps)")
    if not args.no_mp4 and not want_mp4:
        print("note: ffmpeg not found on PATH, no MP4 written (the GIF has every frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
