"""`motion-rvq-eval ckpt_path=P [overrides]` (and `python -m motion_rvq.eval`): conf/eval.yaml.

Evaluates a checkpoint on a split (default test) by the published tokenizer protocol
(`motion_rvq.protocol`: crops, repeats and what their interval means), with the checkpoint's
model and normalisation statistics.

The data: the checkpoint's own training data, with the command line's `data.key=value` on top,
unless `data=NAME` is given (`motion_rvq.runs.data.choose_data`); eval.json and the summary line
name the data and split.

Writes `eval.json` (atomically) in the run dir and prints one summary line.
"""

from __future__ import annotations

import logging
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf, open_dict

from datamodules.datamodule import MotionDataWarning
from motion_rvq.atomic import save_json_atomic
from motion_rvq.cli.common import CONFIG_DIR, fail, require, said
from motion_rvq.config.checks import checked_hydra_main
from motion_rvq.config.resolvers import RUN_CONFIG
from motion_rvq.config.schema import EvaluatorConfig, build
from motion_rvq.eval_set import TEXTS_DIR, eval_set
from motion_rvq.evaluator import evaluator_files, load_evaluator, meta_std_warning, std_ratios
from motion_rvq.inference import load_tokenizer, resolve_device
from motion_rvq.protocol import PROTOCOLS, EvalConfigError, evaluate_motions, read_eval_split
from motion_rvq.runs.data import choose_data, describe_data, make_datamodule
from motion_rvq.runs.lock import holding
from motion_rvq.runs.resume import restore_hydra_record
from motion_rvq.training.logging import quiet_lightning_tips


def run_eval(
    cfg: DictConfig,
    run_dir: str | Path,
    overrides: Sequence[str] | None = None,
    data_choice: str | None = None,
) -> dict[str, Any]:
    """Evaluate as `cfg` says; writes and returns eval.json's contents.

    `overrides`: the command line's; without `data=` among them the checkpoint's own training
    data is evaluated (`choose_data`). None: `cfg.data` as composed.
    """
    ckpt_path = require(cfg, "ckpt_path", "PATH/TO/last.ckpt", "motion-rvq-eval")
    tokenizer = load_tokenizer(ckpt_path, map_location=resolve_device(str(cfg.get("device", "auto"))))
    cfg, data = choose_data(cfg, tokenizer, overrides, data_choice)
    if not any(o.lstrip("+").startswith("data.on_bad_file=") for o in overrides or []):
        with open_dict(cfg):  # a bad motion (NaN, unreadable) is left out by name, never a NaN figure
            cfg.data.on_bad_file = "skip"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MotionDataWarning)
        dm = make_datamodule(cfg)
        dm.use_statistics(tokenizer.mean, tokenizer.std, f"the checkpoint {ckpt_path}")  # not the data's
        split = read_eval_split(dm, str(cfg.split))
    skipped = [str(w.message) for w in caught if issubclass(w.category, MotionDataWarning)]
    for message in skipped:
        print(f"motion-rvq-eval: {message}", file=sys.stderr)
    if dm.feature_dim != tokenizer.feature_dim:
        raise EvalConfigError(
            f"data {dm.data_dir} has {dm.feature_dim} features per frame, but the checkpoint {ckpt_path} was "
            f"trained on {tokenizer.feature_dim}: evaluate it on matching data (data=...)"
        )
    settings = build(EvaluatorConfig, _node(cfg, "evaluator"))
    protocol = str(OmegaConf.select(cfg, "eval.protocol", default="auto"))
    if protocol == "auto":
        protocol = "momask" if settings.given else "mpjpe"
    if protocol not in PROTOCOLS:  # before the evaluator is asked for: that is not what is wrong
        raise EvalConfigError(f"eval.protocol={protocol!r}: expected auto or one of {', '.join(PROTOCOLS)}")
    evaluator, motions, extra = None, split.motions, {}
    if protocol != "mpjpe":
        evaluator, motions, extra = _evaluator_inputs(settings, protocol, tokenizer, dm, split)
    result = evaluate_motions(
        tokenizer,
        motions,
        max_length=int(dm.max_length),
        batch_size=int(cfg.batch_size),
        repeats=int(cfg.repeats),
        crop=str(cfg.crop),
        seed=int(cfg.seed),
        protocol=protocol,
        evaluator=evaluator,
    )
    result.update(
        split=str(cfg.split),
        split_file=split.split,
        data=data.name,
        data_source=data.source,
        data_dir=str(dm.data_dir),
        ckpt_path=str(Path(ckpt_path).resolve()),
        step=tokenizer.step,
        normalization="checkpoint",
        skipped_files=[line.strip() for message in skipped for line in message.splitlines()[1:]],
        **extra,
    )
    save_json_atomic(Path(run_dir) / "eval.json", result)
    return result


def _node(cfg: DictConfig, key: str) -> dict[str, Any]:
    node = cfg.get(key)
    return {} if node is None else OmegaConf.to_container(node, resolve=True)  # type: ignore[return-value]


def _evaluator_inputs(
    settings: EvaluatorConfig, protocol: str, tokenizer: Any, dm: Any, split: Any
) -> tuple[Any, list, dict[str, Any]]:
    """The user's evaluator, the loader's motions (`motion_rvq.eval_set`) and what eval.json says of them."""
    if not settings.given:
        raise EvalConfigError(
            f"eval.protocol={protocol} needs the text-to-motion evaluator: evaluator.dir=<its checkpoints/ folder>"
        )
    files = evaluator_files(
        settings.dir, settings.checkpoint, settings.mean_path, settings.std_path, str(settings.dataset),
        feature_dim=tokenizer.feature_dim,
    )  # fmt: skip
    evaluator = load_evaluator(files, tokenizer.device, bool(settings.trust_checkpoint))
    warning = meta_std_warning(evaluator.std, tokenizer.std)
    if warning:
        said(f"motion-rvq-eval: warning: {warning}", sys.stderr, logging.WARNING)
    entries = eval_set(split.names, split.motions, int(dm.min_length), Path(dm.data_dir) / TEXTS_DIR)
    if entries.skipped:
        said(
            f"motion-rvq-eval: left out {len(entries.skipped)} motion(s) with NaN or Inf: "
            + ", ".join(entries.skipped[:10]) + (" ..." if len(entries.skipped) > 10 else ""),
            sys.stderr, logging.WARNING,
        )  # fmt: skip
    extra = {
        "evaluator": {"checkpoint": str(files.checkpoint), "mean": str(files.mean), "std": str(files.std)},
        "evaluator_std_ratios": std_ratios(evaluator.std, tokenizer.std),
        "num_entries": len(entries.names),
        "num_clips": entries.num_clips,
        "skipped_non_finite": entries.skipped,
    }
    return evaluator, entries.motions, extra


def _summary(result: dict[str, Any], run_dir: Path) -> str:
    line = (
        f"motion-rvq-eval: {describe_data(result['data'], result['data_dir'], result['data_source'], result['split'])}: "
        f"{result['num_motions']} motions, {result['num_frames']} frames: "
    )
    if result["protocol"] != "mpjpe":
        line += f"FID {result['fid']:.3f} (+/- {result['fid_ci95']:.3f}), Diversity " + (
            f"{result['diversity']:.3f} (real {result['diversity_real']:.3f})"
            if result["diversity"] is not None
            else "n/a (too few samples)"
        )
        line += (
            f", protocol={result['protocol']} {result['samples_per_repeat']} samples x {result['repeats']}; "
        )
    return line + (
        f"MPJPE {result['mpjpe_mm']:.2f} mm (+/- {result['mpjpe_mm_ci95']:.2f}, {result['repeats']} "
        f"repeats, crop={result['crop']}), PA-MPJPE {result['pa_mpjpe_mm']:.2f}, accel "
        f"{result['accel_error_mm']:.2f} mm/frame^2, by depth "
        + " ".join(f"{v:.1f}" for v in result["mpjpe_mm_by_depth"])
        + f", {result['bits_per_second']:.0f} bit/s -> {run_dir / 'eval.json'}"
    )


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="eval")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    quiet_lightning_tips()
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    try:
        # one eval at a time in a directory (two started in the same second share one); one into a
        # training run's directory leaves that run's .hydra/ as its first session wrote it
        with holding(run_dir, "motion-rvq-eval", who="an eval"):
            try:
                result = run_eval(
                    cfg, run_dir, list(hydra_cfg.overrides.task), hydra_cfg.runtime.choices.get("data")
                )
            finally:
                if (run_dir / RUN_CONFIG).is_file():
                    restore_hydra_record(run_dir)
    except Exception as e:
        fail("motion-rvq-eval", e, run_dir)
    said(_summary(result, run_dir))
    return result["mpjpe_mm"]


def cli() -> None:
    """`motion-rvq-eval`: the command line's keys checked (one line per mistake), then the Hydra app."""
    checked_hydra_main("motion-rvq-eval", CONFIG_DIR, "eval", main)
