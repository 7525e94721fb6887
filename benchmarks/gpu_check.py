"""One-GPU check of motion-rvq: environment, throughput, and bf16-mixed against fp32.

Sized to finish in under 10 minutes on one H100 with the defaults (estimated, not yet timed on one).
The stages run cheapest first, each printing its lines as they are measured and rewriting
gpu_check.json in `--out`, so that a run cut short still leaves what it measured; the compiled
lines come last, and none starts once 60% of `--budget-s` has passed:

1. The environment: GPU, driver-visible memory, torch / CUDA / cuDNN / Lightning versions.
2. The bare step (forward with quantization dropout, loss, backward, AdamW; no Lightning loop,
   whose logging reads values back) on a device-resident padded batch, eager, bf16-mixed and
   fp32, under `torch.cuda.set_sync_debug_mode("error")`: steps/s, and FAIL at any host
   synchronisation.
3. Throughput: a real Lightning fit of the seed model (the default model config) on batches of
   `--batch` x `--frames`-frame windows (256 x 64, as MoMask trains its tokenizer) of synthetic
   motion, TensorBoard logging every step (read back as trainer=gpu does), in bf16-mixed and in
   fp32; steps/s and frames/s over `--bench-steps` steps after `--warmup` warm-up steps (data
   loading in `--workers` processes included); and the host synchronisations in the loop over
   those steps (`set_sync_debug_mode("warn")`, Lightning's code included): FAIL at more than the
   scalars' one read per log_every_n_steps steps, give or take one.
4. Quality (PASS / FAIL): the real `motion-rvq-train trainer=gpu` on the default data (data=demo,
   built from pybullet's mocap clips on first use; the overrides after the options go to it, such
   as `+data.builder_kwargs.motions_dir=DIR/motions` for benchmarks/offline_bundle.sh's clips)
   for `--steps` steps with the same seed and a cosine learning-rate decay to 0 (the final models
   are settled ones, not points of a noisy trajectory), once with trainer.precision=32-true and
   once with bf16-mixed; bf16's final val/mpjpe_mm (metrics.json) must lie within `--tolerance`
   (2%) of fp32's.
5. Unless `--no-compile`: the eager checks' verdict ("PASS so far" or "FAIL so far", printed and
   saved), then the bare step compiled (model.compile's whole-step graph, one per
   dropout depth, each compiled before the checked steps) in both precisions, under the same
   sync check, and the bf16-mixed throughput fit with model.compile on.

    benchmarks/gpu_check.sh [--steps 2000] [--bench-steps 60] [--no-compile] [--out DIR]
    python benchmarks/gpu_check.py --device cpu --steps 2 --batch 4 --bench-steps 2 --warmup 1 \
        --motions 64 --workers 0 --sync-steps 2 --compile-backend eager   # every code path, no GPU

Exit status: 0 PASS, 1 FAIL (a training failed, bf16 off by more than the tolerance, or a host
synchronisation in the bare step or past the scalars' in the loop), 2 no CUDA device.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import lightning as L
import torch

from motion_rvq.atomic import save_text_atomic

ROOT = Path(__file__).resolve().parent.parent
PRECISIONS = ("32-true", "bf16-mixed")


def environment(device: str) -> dict[str, str]:
    env = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda": str(torch.version.cuda),
        "cudnn": str(torch.backends.cudnn.version()) if torch.backends.cudnn.is_available() else "none",
        "lightning": L.__version__,
        "device": "cpu",
    }
    if device == "cuda":
        props = torch.cuda.get_device_properties(0)
        env["device"] = f"{props.name}, {props.total_memory / 2**30:.0f} GiB, sm_{props.major}{props.minor}"
        env["gpus_visible"] = str(torch.cuda.device_count())
        env["tf32"] = (
            f"cudnn {torch.backends.cudnn.allow_tf32}, matmul {torch.backends.cuda.matmul.allow_tf32}"
        )
    return env


def train_command() -> list[str]:
    """`motion-rvq-train`, the console script beside this Python, else the one on PATH."""
    here = Path(sys.executable).parent / "motion-rvq-train"
    found = here if here.exists() else shutil.which("motion-rvq-train")
    if found is None:
        raise SystemExit("gpu_check: motion-rvq-train not found: install the project (pip install -e .)")
    return [str(found)]


def quality_run(args: argparse.Namespace, precision: str, out: Path, data_dir: Path) -> dict:
    """The real training command for `args.steps` steps; its metrics.json, and the wall time."""
    run_dir = out / f"quality_{precision}"
    overrides = [
        "trainer=gpu",
        f"trainer.precision={precision}",
        f"trainer.max_steps={args.steps}",
        f"trainer.val_check_interval={args.steps}",
        "optim.schedule=cosine",  # annealed to 0: both runs end settled, so noise does not decide
        f"callbacks.checkpoint.every_n_train_steps={args.steps}",
        "callbacks.progress_bar=none",
        f"seed={args.seed}",
        f"hydra.run.dir={run_dir}",
    ]
    if args.device == "cpu":
        overrides.append("trainer.accelerator=cpu")
    overrides += args.override
    env = {**os.environ, "MOTION_RVQ_DATA_DIR": str(data_dir)}
    start = time.perf_counter()
    proc = subprocess.run(train_command() + overrides, capture_output=True, text=True, env=env, cwd=ROOT)
    took = time.perf_counter() - start
    (run_dir / "gpu_check.log").parent.mkdir(parents=True, exist_ok=True)
    (run_dir / "gpu_check.log").write_text(proc.stdout + "\n--- stderr ---\n" + proc.stderr)
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        metrics = {"status": "failed", "error": "no metrics.json"}
    if proc.returncode != 0 and metrics.get("status") == "completed":
        metrics = {**metrics, "status": "failed", "error": f"exit {proc.returncode}"}
    if metrics.get("status") != "completed":
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        print(
            f"  {precision}: training failed ({metrics.get('error')}); log in {run_dir / 'gpu_check.log'}\n{tail}"
        )
    return {"precision": precision, "wall_s": took, **metrics}


class StepTimer(L.Callback):
    """Wall time from the end of step `warmup` to the end of the last step (device synchronised)."""

    def __init__(self, warmup: int, device: str) -> None:
        self.warmup, self.device = warmup, device
        self.start = self.end = 0.0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step not in (self.warmup, trainer.max_steps):
            return
        if trainer.global_step == self.warmup and pl_module._compiled_step is not None:
            compile_every_depth(trainer, pl_module, batch)
        if self.device == "cuda":
            torch.cuda.synchronize()
        if trainer.global_step == self.warmup:
            self.start = time.perf_counter()
        else:
            self.end = time.perf_counter()


class LoopSyncs(L.Callback):
    """Host synchronisations in a real fit's loop (Lightning's code and the module's hooks
    included), counted from the end of step `start` to the end of step `stop`: every warning of
    `torch.cuda.set_sync_debug_mode("warn")`. Expected: the scalars' one read per
    `log_every_n_steps` steps. Put after StepTimer, whose own synchronize it must not count."""

    def __init__(self, start: int, stop: int) -> None:
        self.start, self.stop = start, stop
        self.count: int | None = None
        self._catching: warnings.catch_warnings | None = None
        self._seen: list = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step == self.start:
            self._catching = warnings.catch_warnings(record=True)
            self._seen = self._catching.__enter__()
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
        elif step == self.stop and self._catching is not None:
            self._finish()
            self.count = sum("synchroniz" in str(w.message) for w in self._seen)

    def on_exception(self, trainer, pl_module, exception) -> None:
        if self._catching is not None:
            self._finish()

    def _finish(self) -> None:
        torch.cuda.set_sync_debug_mode(0)
        self._catching.__exit__(None, None, None)
        self._catching = None


def compile_every_depth(trainer: L.Trainer, module: L.LightningModule, batch: dict) -> None:
    """Compile the step at every quantization-dropout depth before the timing starts (a fit draws
    new depths as it goes, each one a compile); the module's weights and buffers are put back."""
    state = copy.deepcopy(module.state_dict())
    motion, mask = batch["motion"].transpose(1, 2), batch["mask"]
    for depth in range(1, module.model.num_quantizers + 1):
        with trainer.precision_plugin.forward_context():
            total = module._compiled_step(motion, mask, depth)[1]
        total.backward()
    module.zero_grad(set_to_none=True)
    module.load_state_dict(state)


def gpu_log_every_n_steps() -> int:
    """trainer=gpu's log_every_n_steps (conf/trainer/gpu.yaml)."""
    from omegaconf import OmegaConf

    return int(OmegaConf.load(ROOT / "conf" / "trainer" / "gpu.yaml").log_every_n_steps)


def throughput_run(args: argparse.Namespace, precision: str, compile_backend: str | None, work: Path) -> dict:
    """A real Lightning fit of the seed model; steps/s and frames/s after the warm-up."""
    from datamodules import MotionDataModule
    from motion_rvq.training.logging import RunLogger
    from motion_rvq.training.module import RVQVAEModule

    L.seed_everything(args.seed, verbose=False)
    dm = MotionDataModule(
        data_dir=work / "synthetic",
        builder="synthetic",
        builder_kwargs={"num_motions": args.motions},
        batch_size=args.batch,
        window_length=args.frames,
        mode="window",
        short_windows="drop",
        min_length=args.frames,
        seed=args.seed,
        num_workers=args.workers,
        pin_memory=args.device == "cuda",
    )
    dm.prepare_data()
    dm.setup("fit")
    model = {"input_dim": 263, "output_dim": 263, "compile": compile_backend or False}  # the seed model
    module = RVQVAEModule(model=model, feature_dim=263, mean=dm.mean, std=dm.std)
    timer = StepTimer(args.warmup, args.device)
    every = gpu_log_every_n_steps()  # as trainer=gpu: every step's scalars, read back in groups
    stop = args.warmup + args.bench_steps - 1  # before the timer's synchronize at the last step
    syncs = LoopSyncs(args.warmup, stop) if args.device == "cuda" and stop > args.warmup else None
    name = f"{precision}_{compile_backend or 'eager'}"
    logger = RunLogger(save_dir=str(work / name), name="tensorboard", version="", default_hp_metric=False)
    trainer = L.Trainer(
        accelerator="gpu" if args.device == "cuda" else "cpu",
        devices=1,
        precision=precision,
        max_steps=args.warmup + args.bench_steps,
        logger=logger,
        callbacks=[timer] + ([syncs] if syncs else []),
        log_every_n_steps=every,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        benchmark=args.device == "cuda",
        deterministic=False,
    )
    if args.device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    trainer.fit(module, datamodule=dm)
    seconds = timer.end - timer.start
    steps_per_s = args.bench_steps / seconds
    peak = torch.cuda.max_memory_allocated() / 2**30 if args.device == "cuda" else float("nan")
    counted = stop - args.warmup
    # the scalars' reads: the module's flush runs after the callbacks' hooks of the same step
    expected = len([s for s in range(args.warmup, stop) if s % every == 0])
    return {
        "precision": precision,
        "compile": compile_backend or "off",
        "steps_per_s": steps_per_s,
        "frames_per_s": steps_per_s * args.batch * args.frames,
        "peak_gib": peak,
        "loop_syncs": None if syncs is None else syncs.count,
        "loop_sync_steps": counted,
        "loop_syncs_expected": expected,
    }


def loop_syncs_ok(t: dict) -> bool:
    """Whether a throughput fit's loop synchronised with the host no more often than its scalars
    are read (one per log_every_n_steps steps), give or take one; not counted on CPU."""
    return t.get("loop_syncs") is None or t["loop_syncs"] <= t["loop_syncs_expected"] + 1


def bare_step_run(args: argparse.Namespace, precision: str, compile_backend: str | None) -> dict:
    """The training step alone (RVQVAE forward with quantization dropout, loss, backward, AdamW),
    outside Lightning, on a device-resident batch with padded motions, after the codebooks'
    one-time initialisation: steps/s, and on CUDA whether it ran under
    `torch.cuda.set_sync_debug_mode("error")`, which raises at any host synchronisation."""
    from motion_rvq.training.module import RVQVAEModule

    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    module = RVQVAEModule(model={"input_dim": 263, "output_dim": 263}, feature_dim=263).to(device)
    module.train()
    if compile_backend:
        module.compile_backend = compile_backend
        module.configure_model()  # the step torch.compile'd whole, fullgraph, as model.compile does
    optimizer = torch.optim.AdamW(module.parameters(), lr=2e-4)
    g = torch.Generator(device=device).manual_seed(args.seed)
    motion = torch.randn(args.batch, 263, args.frames, device=device, generator=g)
    lengths = torch.randint(args.frames // 2, args.frames + 1, (args.batch,), device=device, generator=g)
    mask = torch.arange(args.frames, device=device)[None, :] < lengths[:, None]
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16-mixed")

    def step(fn, depth: int | None = None) -> None:
        if depth is None:
            depth = module.model.quantizer.draw_num_active()  # the host's draw, before the step
        with autocast:
            total = fn(motion, mask, depth)[1]
        total.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    step(module._model_step)  # the codebooks' initialisation: a host decision, once, eager
    fn = module._step_function()
    if compile_backend:  # every dropout depth's graph compiled before the checked, timed steps
        for depth in range(1, module.model.num_quantizers + 1):
            step(fn, depth)
    for _ in range(args.warmup):
        step(fn)
    sync = "n/a (cpu)"
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
    try:
        start = time.perf_counter()
        for _ in range(args.sync_steps):
            step(fn)
        if device.type == "cuda":
            torch.cuda.set_sync_debug_mode(0)
            torch.cuda.synchronize()
            sync = "none"
        seconds = time.perf_counter() - start
    except RuntimeError as e:
        if device.type != "cuda" or "synchroniz" not in str(e):
            raise
        torch.cuda.set_sync_debug_mode(0)
        return {"precision": precision, "compile": compile_backend or "off", "steps_per_s": float("nan"),
                "sync": f"FOUND: {' '.join(str(e).split())[:300]}"}  # fmt: skip
    finally:
        if device.type == "cuda":
            torch.cuda.set_sync_debug_mode(0)
    return {
        "precision": precision,
        "compile": compile_backend or "off",
        "steps_per_s": args.sync_steps / seconds,
        "sync": sync,
    }


def quiet_lightning() -> None:
    """No start-up banners and tips from the in-process fits: the table is the output."""
    for name in ("lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    parser.add_argument("--steps", type=int, default=2000, help="training steps of each quality run")
    parser.add_argument(
        "--tolerance", type=float, default=0.02, help="allowed |bf16 - fp32| / fp32 of val/mpjpe_mm"
    )
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--batch", type=int, default=256, help="throughput: windows per batch")
    parser.add_argument("--frames", type=int, default=64, help="throughput: frames per window")
    parser.add_argument("--motions", type=int, default=1024, help="throughput: synthetic motions")
    parser.add_argument("--workers", type=int, default=4, help="throughput: data loader workers")
    parser.add_argument("--warmup", type=int, default=10, help="throughput: steps left out of the timing")
    parser.add_argument("--bench-steps", type=int, default=60, help="throughput: timed steps")
    parser.add_argument("--sync-steps", type=int, default=30, help="bare steps under the sync check")
    parser.add_argument("--compile-backend", default="inductor", help="the compiled lines' backend")
    parser.add_argument(
        "--no-compile", action="store_true", help="skip the compiled lines (bare step, throughput)"
    )
    parser.add_argument(
        "--budget-s", type=float, default=540, help="start no compiled line past 60%% of this"
    )
    parser.add_argument("--out", type=Path, help="where runs and gpu_check.json go (default: a temp dir)")
    parser.add_argument("override", nargs="*", help="more motion-rvq-train overrides for the quality runs")
    args = parser.parse_args()
    if args.warmup < 1 or args.bench_steps < 1 or args.steps < 1:
        parser.error("--warmup, --bench-steps and --steps must be >= 1")

    if args.device == "cuda" and not torch.cuda.is_available():
        print(
            f"gpu_check: no CUDA device (torch {torch.__version__}, built with CUDA {torch.version.cuda}): "
            "run it on a machine with an NVIDIA GPU and a CUDA build of torch, or pass --device cpu for a "
            "smoke run",
            file=sys.stderr,
        )
        return 2
    quiet_lightning()
    start = time.perf_counter()
    out = (args.out or Path(tempfile.mkdtemp(prefix="gpu_check_"))).resolve()
    out.mkdir(parents=True, exist_ok=True)
    data_dir = Path(os.environ.get("MOTION_RVQ_DATA_DIR", out / "data"))
    env = environment(args.device)
    summary: dict = {
        "environment": env,
        "bare_step": [],
        "throughput": [],
        "throughput_note": None,
        "quality": [],
        "relative_difference": None,
        "verdict": "incomplete",
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
    }

    def save() -> None:  # after every stage: a run cut short still leaves what it measured
        save_text_atomic(out / "gpu_check.json", json.dumps(summary, indent=2, default=str))

    def compile_time_left() -> bool:
        spent = time.perf_counter() - start
        if spent <= 0.6 * args.budget_s:
            return True
        summary["throughput_note"] = (
            f"compiled lines skipped: {spent:.0f} s spent of a {args.budget_s:.0f} s budget"
        )
        return False

    print("environment: " + ", ".join(f"{k} {v}" for k, v in env.items()), flush=True)
    print(f"the cheap checks first, each line as it is measured; compiled ones last, within "
          f"60% of a {args.budget_s:.0f} s budget; {out / 'gpu_check.json'} after each", flush=True)  # fmt: skip

    def bare(precision: str, backend: str | None) -> None:
        try:
            b = bare_step_run(args, precision, backend)
        except Exception as e:  # a compile failure is reported, the check goes on
            b = {"precision": precision, "compile": backend or "off", "steps_per_s": float("nan"),
                 "sync": f"failed: {type(e).__name__}: {' '.join(str(e).split())[:200]}"}  # fmt: skip
        summary["bare_step"].append(b)
        print(f"{'bare step':<12} {bare_line(b)}", flush=True)
        save()

    def throughput(precision: str, backend: str | None) -> None:
        try:
            t = throughput_run(args, precision, backend, out / "throughput")
        except Exception as e:  # reported; an eager fit's failure fails the check, a compiled one's not
            why = f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"
            if backend is None:
                t = {"precision": precision, "compile": "off", "steps_per_s": float("nan"),
                     "frames_per_s": float("nan"), "peak_gib": float("nan"), "loop_syncs": None,
                     "error": why}  # fmt: skip
            else:
                summary["throughput_note"] = f"compiled line failed: {why}"
                save()
                return
        summary["throughput"].append(t)
        print(f"{'throughput':<12} {throughput_line(t)}", flush=True)
        save()

    print(f"bare step: seed model, padded batch {args.batch} x {args.frames} frames, {args.sync_steps} steps "
          "under set_sync_debug_mode('error')", flush=True)  # fmt: skip
    for precision in PRECISIONS:
        bare(precision, None)
    print(f"throughput: seed model, batch {args.batch} x {args.frames} frames, {args.bench_steps} steps "
          f"after {args.warmup} warm-up", flush=True)  # fmt: skip
    for precision in ("bf16-mixed", "32-true"):
        throughput(precision, None)

    print(
        f"quality: motion-rvq-train trainer=gpu, data=demo, {args.steps} steps (cosine lr), seed {args.seed}",
        flush=True,
    )
    for precision in PRECISIONS:
        q = quality_run(args, precision, out, data_dir)
        summary["quality"].append(q)
        print(f"{'quality':<12} {quality_line(q)}", flush=True)
        save()
    by = {q["precision"]: q for q in summary["quality"]}
    ok = all(q.get("status") == "completed" and isinstance(q.get("val/mpjpe_mm"), float) for q in by.values())
    rel = None
    if ok:
        ref, bf16 = by["32-true"]["val/mpjpe_mm"], by["bf16-mixed"]["val/mpjpe_mm"]
        rel = (bf16 - ref) / ref
        ok = abs(rel) <= args.tolerance
    summary["relative_difference"] = rel

    def passed() -> tuple[bool, bool, bool]:
        no_sync = all(b["sync"] in ("none", "n/a (cpu)") for b in summary["bare_step"])
        loop_ok = all(loop_syncs_ok(t) and "error" not in t for t in summary["throughput"])
        return ok and no_sync and loop_ok, no_sync, loop_ok

    if not args.no_compile:  # the eager checks' verdict first, should the compiled lines not finish
        summary["verdict"] = f"{'PASS' if passed()[0] else 'FAIL'} so far (the compiled lines next)"
        print(f"verdict of the eager checks: {summary['verdict']}", flush=True)
        save()
        for precision in PRECISIONS:
            if compile_time_left():
                bare(precision, args.compile_backend)
        if compile_time_left():
            throughput("bf16-mixed", args.compile_backend)

    _, no_sync, loop_ok = passed()
    print()
    print(
        f"motion-rvq gpu_check on {env['device']} (torch {env['torch']}, CUDA {env['cuda']}, cuDNN {env['cudnn']})"
    )
    print(f"{'throughput':<12} {'precision':<11} {'compile':<9} {'steps/s':>8} {'frames/s':>11} {'peak GiB':>9}"
          "  loop host syncs")  # fmt: skip
    for t in summary["throughput"]:
        print(f"{'':<12} {throughput_line(t)}")
    if summary["throughput_note"]:
        print(f"{'':<12} ({summary['throughput_note']})")
    print(f"{'bare step':<12} {'precision':<11} {'compile':<9} {'steps/s':>8}  host syncs")
    for b in summary["bare_step"]:
        print(f"{'':<12} {bare_line(b)}")
    print(f"{'quality':<12} {'precision':<11} {'status':<9} {'mpjpe mm':>8} {'wall s':>11}")
    for q in summary["quality"]:
        print(f"{'':<12} {quality_line(q)}")
    verdict = "PASS" if passed()[0] else "FAIL"
    diff = f"{rel:+.2%}" if rel is not None else "n/a"
    print(
        f"{verdict}: bf16-mixed val/mpjpe_mm vs fp32 {diff} (limit +-{args.tolerance:.0%}), {args.steps} steps; "
        f"host synchronisation in the bare step: {'none' if no_sync else 'FOUND'}; "
        f"in the Lightning loop: {'the scalars reads only' if loop_ok else 'MORE, or a fit failed'}"
    )
    print(f"total {time.perf_counter() - start:.0f} s; runs and gpu_check.json in {out}")
    summary["verdict"] = verdict
    save()
    return 0 if verdict == "PASS" else 1


def throughput_line(t: dict) -> str:
    if "error" in t:
        return f"{t['precision']:<11} {t['compile']:<9} failed: {t['error']}"
    shown = "n/a (cpu)" if t.get("loop_syncs") is None else (
        f"{t['loop_syncs']} in {t['loop_sync_steps']} steps (the scalars' reads: {t['loop_syncs_expected']})"
    )  # fmt: skip
    return (
        f"{t['precision']:<11} {t['compile']:<9} {t['steps_per_s']:>8.2f} "
        f"{t['frames_per_s']:>11,.0f} {t['peak_gib']:>9.2f}  {shown}"
    )


def bare_line(b: dict) -> str:
    return f"{b['precision']:<11} {b['compile']:<9} {b['steps_per_s']:>8.2f}  {b['sync']}"


def quality_line(q: dict) -> str:
    mpjpe = q.get("val/mpjpe_mm")
    shown = f"{mpjpe:.2f}" if isinstance(mpjpe, float) else "n/a"
    return f"{q['precision']:<11} {q.get('status', '?'):<9} {shown:>8} {q['wall_s']:>11.0f}"


if __name__ == "__main__":
    sys.exit(main())
