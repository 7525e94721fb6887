"""Training throughput of the seed model on CPU, against the FLOP bound of its step.

A real Lightning fit (the project's LightningModule, MotionDataModule in window mode on the
synthetic data, TensorBoard logging every step, EMA codebook updates) at batch 64 of 64-frame
windows, timed per part with hooks: data, forward (quantizer separately), backward,
optimizer, logging. The bound is the step's convolution and distance-matmul FLOPs (forward and
backward; counted from the layers' real shapes) at the GEMM rate of a 4096x256 @ 256x512
matmul measured in the same run (the best of three bursts: before, between and after the timings;
and of the CPU GEMM engines torch has, torch.mm and oneDNN: motion_rvq/model/cpu_gemm.py).

    python benchmarks/bench_train.py [--steps 12] [--batch 64] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import lightning as L
import torch
from machine import cpu_model, engine_line, gemm_cases  # benchmarks/machine.py: python benchmarks/<x>.py
from torch import nn

from datamodules import MotionDataModule
from motion_rvq.model import cpu_gemm, rowconv
from motion_rvq.training.fit import keep_freed_memory
from motion_rvq.training.logging import RunLogger
from motion_rvq.training.module import RVQVAEModule

SEED_MODEL = dict(input_dim=263, output_dim=263)


def conv_flops(model: nn.Module, batch: torch.Tensor) -> tuple[float, float]:
    """(forward, backward) FLOPs of every Conv1d / ConvTranspose1d for one batch (B, D, N).

    Forward: 2 x MACs. Backward: the weight gradient (same MACs) and the input gradient (same
    MACs) except for the first layer, whose input (the data) needs none.
    """
    macs: list[tuple[str, float]] = []

    def hook(name: str):
        def record(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
            k = module.kernel_size[0]
            if isinstance(module, nn.ConvTranspose1d):  # each input step scatters into k outputs
                count = inputs[0].shape[0] * inputs[0].shape[2] * module.in_channels * module.out_channels * k
            else:
                count = output.shape[0] * output.shape[2] * module.in_channels * module.out_channels * k
            macs.append((name, float(count)))

        return record

    handles = [
        m.register_forward_hook(hook(n))
        for n, m in model.named_modules()
        if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d))
    ]
    with torch.no_grad(), rowconv.disabled():  # the fast CPU paths call no convolution module
        model.eval()
        model(batch)
        model.train()
    for h in handles:
        h.remove()
    forward = 2 * sum(c for _, c in macs)
    backward = 2 * forward - 2 * macs[0][1]
    return forward, backward


def gemm_rates(repeats: int = 20) -> dict[str, float]:
    """FLOP/s of a 4096x256 @ 256x512 matmul by each CPU GEMM engine, the best of `repeats`."""
    rates = {}
    for name, fn in gemm_cases(4096, 256, 512).items():
        fn()
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - start)
        rates[name] = 2 * 4096 * 256 * 512 / best
    return rates


class PartTimer(L.Callback):
    """Wall time of each part of each training step, from Lightning's hooks and module hooks."""

    def __init__(self, skip: int) -> None:
        self.skip = skip
        self.parts: dict[str, list[float]] = {
            k: [] for k in ("data", "forward", "quantizer", "backward", "optimizer", "logging", "step")
        }
        self._t: dict[str, float] = {}
        self._quantizer = 0.0

    def attach(self, module: RVQVAEModule) -> None:
        quantizer = module.model.quantizer

        def pre(*_):
            self._t["q0"] = time.perf_counter()

        def post(*_):
            self._quantizer += time.perf_counter() - self._t["q0"]

        quantizer.register_forward_pre_hook(pre)
        quantizer.register_forward_hook(post)
        module.log = self._timed(module.log, "log_in_step")
        scalars = module._scalars
        scalars.record = self._timed(scalars.record, "log_in_step")
        # written in the module's on_train_batch_end, after this callback's: counted in `log_write`
        # when the next step starts, and taken out of its `data`
        scalars.flush = self._timed(scalars.flush, "log_write")

    def _timed(self, original, key: str):
        """`original`, with the time spent in it added to self._t[key]."""

        def timed(*args, **kwargs):
            start = time.perf_counter()
            out = original(*args, **kwargs)
            self._t[key] = self._t.get(key, 0.0) + time.perf_counter() - start
            return out

        return timed

    def _keep(self, trainer: L.Trainer) -> bool:
        return trainer.global_step > self.skip

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        now = time.perf_counter()
        written = self._t.get("log_write", 0.0)  # the previous step's scalars, after its end
        if "end" in self._t and self._keep(trainer):
            self.parts["data"].append(now - self._t["end"] - written)
            self.parts["logging"][-1] += written
        self._t.update(start=now, log_in_step=0.0, log_write=0.0)
        self._quantizer = 0.0

    def on_before_backward(self, trainer, pl_module, loss):
        self._t["fwd_end"] = time.perf_counter()

    def on_after_backward(self, trainer, pl_module):
        self._t["bwd_end"] = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        now = time.perf_counter()
        if self._keep(trainer):
            t = self._t
            self.parts["forward"].append(t["fwd_end"] - t["start"] - self._quantizer - t["log_in_step"])
            self.parts["quantizer"].append(self._quantizer)
            self.parts["backward"].append(t["bwd_end"] - t["fwd_end"])
            self.parts["optimizer"].append(now - t["bwd_end"])
            self.parts["logging"].append(t["log_in_step"])
            self.parts["step"].append(now - t["start"])
        self._t["end"] = now


def bare_step_figures(batch: int, frames: int, rounds: int, compile_backend: str | None) -> dict[str, float]:
    """Seconds per bare training step (the module's `_model_step`: forward, quantizer, loss; then
    backward; no optimizer, no Lightning) of the seed model on one batch, interleaved: unpadded
    (mask None), the same batch with 2% of its frames padded (the masked path: padded frames out
    of the BatchNorm statistics, padded latent steps in the quantizer), unpadded with the other
    CPU GEMM engine than this process's (`cpu_gemm.using`: "blas" runs the row layout and
    torch.mm, "onednn" channels-last oneDNN convolutions and oneDNN's products), unpadded with
    the networks as the torch modules they are on (B, C, N) tensors (`rowconv.disabled`), and
    compiled with `compile_backend` (unpadded) when given."""
    torch.manual_seed(0)
    module = RVQVAEModule(model={**SEED_MODEL, "quantization_dropout": 0.0}, feature_dim=263)
    module.train()
    motion = torch.randn(batch, 263, frames)
    mask = torch.ones(batch, frames, dtype=torch.bool)
    short = max(1, round(0.02 * batch * frames / (frames // 2)))  # 2% of the frames padded
    mask[:short, frames // 2 :] = False
    module._model_step(motion, mask, None)  # initialises the codebooks

    def step(fn, m):
        def run() -> None:
            fn(motion, m, None)[1].backward()
            module.zero_grad(set_to_none=True)

        return run

    other = other_engine_name()
    cases = {"unpadded": step(module._model_step, None), "padded_2pct": step(module._model_step, mask)}
    if other == "blas" or cpu_gemm.onednn_available():

        def other_engine() -> None:
            with cpu_gemm.using(other):
                step(module._model_step, None)()

        cases["other_engine"] = other_engine

    def torch_modules() -> None:
        with rowconv.disabled():
            step(module._model_step, None)()

    cases["torch_modules"] = torch_modules
    if compile_backend:
        module.compile_backend = compile_backend
        module.configure_model()
        compiled = module._step_function()
        start = time.perf_counter()
        step(compiled, None)()  # compiles
        cases["compiled"] = step(compiled, None)
        compile_s = time.perf_counter() - start
    samples: dict[str, list[float]] = {k: [] for k in cases}
    names = list(cases)
    for r in range(rounds):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            start = time.perf_counter()
            cases[name]()
            samples[name].append(time.perf_counter() - start)
    out = {k: statistics.median(v) for k, v in samples.items()}
    if compile_backend:
        out["compile_s"] = compile_s
    return out


def logging_figures(keys: int = 21, steps: int = 300, rounds: int = 2) -> dict[str, float]:
    """Host seconds per step of writing `keys` scalars every step to TensorBoard, through
    Lightning's `self.log_dict` against through `StepScalars` (what the module does), from fits of
    a one-layer model (nothing else to time) minus a fit that logs nothing; interleaved, the best
    of `rounds` each."""
    from motion_rvq.training.scalars import StepScalars

    class Tiny(L.LightningModule):
        def __init__(self, how: str) -> None:
            super().__init__()
            self.layer, self.how, self.scalars = nn.Linear(4, 4), how, StepScalars()

        def training_step(self, batch, batch_idx):
            loss = self.layer(batch[0]).square().mean()
            values = {f"train/k{i}": loss.detach() * i for i in range(keys)}
            if self.how == "self.log":
                self.log_dict(values, on_step=True, on_epoch=False, batch_size=8)
            elif self.how == "StepScalars":
                self.scalars.record(self.trainer, self.global_step, values, {})
            return loss

        def on_train_batch_end(self, outputs, batch, batch_idx):
            self.scalars.flush(self.trainer, before=self.global_step)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.01)

    data = torch.utils.data.DataLoader(
        torch.utils.data.TensorDataset(torch.randn(8 * steps, 4)), batch_size=8
    )
    best: dict[str, float] = {}
    for _ in range(rounds):
        for how in ("none", "self.log", "StepScalars"):
            trainer = L.Trainer(
                max_steps=steps,
                logger=RunLogger(save_dir=tempfile.mkdtemp(prefix="bench_log_"), name="tb", version=""),
                log_every_n_steps=1,
                enable_checkpointing=False,
                enable_progress_bar=False,
                enable_model_summary=False,
                accelerator="cpu",
            )
            start = time.perf_counter()
            trainer.fit(Tiny(how), train_dataloaders=data)
            best[how] = min(best.get(how, float("inf")), (time.perf_counter() - start) / steps)
    return {how: best[how] - best["none"] for how in ("self.log", "StepScalars")}


def other_engine_name() -> str:
    """The CPU GEMM engine this process does not use."""
    return "blas" if cpu_gemm.engine() == "onednn" else "onednn"


def engines_text(engine: str) -> str:
    """What a bare step runs with `engine`."""
    if engine == "blas":
        return "blas: the row layout and torch.mm"
    return "onednn: channels-last oneDNN convolutions and oneDNN's products"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json")
    parser.add_argument("--rounds", type=int, default=9, help="bare steps of each kind, interleaved")
    parser.add_argument(
        "--compile-backend", default="inductor", help="the compiled bare step's backend ('none': skip it)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as motion-rvq-train does
    L.seed_everything(0, verbose=False)
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))

    dm = MotionDataModule(
        data_dir=work / "synthetic",
        builder="synthetic",
        builder_kwargs={"num_motions": 256},
        batch_size=args.batch,
        window_length=args.frames,
        mode="window",
        short_windows="drop",
        min_length=args.frames,
        seed=0,
    )
    dm.prepare_data()
    dm.setup("fit")
    module = RVQVAEModule(
        model={**SEED_MODEL, "quantization_dropout": 0.0}, feature_dim=263, mean=dm.mean, std=dm.std
    )
    fwd_conv, bwd_conv = conv_flops(module.model, torch.randn(args.batch, 263, args.frames))
    vectors = args.batch * args.frames // module.model.downsampling_ratio
    q = module.model.quantizer
    distance = q.num_quantizers * vectors * q.num_embeddings * q.layers[0].dim * 2
    step_flops = fwd_conv + bwd_conv + distance

    timer = PartTimer(skip=args.warmup)
    timer.attach(module)
    logger = RunLogger(save_dir=str(work), name="tensorboard", version="", default_hp_metric=False)
    trainer = L.Trainer(
        max_steps=args.warmup + args.steps,
        logger=logger,
        callbacks=[timer],
        log_every_n_steps=1,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        deterministic=True,
        accelerator="cpu",
    )
    bursts = [gemm_rates()]  # the machine's GEMM rate wanders: its best of three bursts, spread out
    trainer.fit(module, datamodule=dm)
    bursts.append(gemm_rates())
    backend = None if args.compile_backend == "none" else args.compile_backend
    bare = bare_step_figures(args.batch, args.frames, args.rounds, backend)
    bursts.append(gemm_rates())
    logs = logging_figures()
    per_engine = {k: max(b[k] for b in bursts) for k in bursts[0]}
    rates = [max(b.values()) for b in bursts]
    rate = max(rates)

    med = {k: statistics.median(v) for k, v in timer.parts.items() if v}
    whole = med["data"] + med["step"]
    bound = step_flops / rate
    frames = args.batch * args.frames
    print(
        f"torch {torch.__version__}, {args.threads} threads, batch {args.batch} x {args.frames} frames, "
        f"medians of {args.steps} steps after {args.warmup} warm-up"
    )
    print(
        f"GEMM rate {rate / 1e9:.0f} GFLOP/s (best of {', '.join(f'{r / 1e9:.0f}' for r in rates)}; "
        f"{engine_line(per_engine)})"
    )
    print(
        f"step FLOPs {step_flops / 1e9:.1f} G (conv fwd {fwd_conv / 1e9:.1f}, conv bwd {bwd_conv / 1e9:.1f}, "
        f"distances {distance / 1e9:.2f}) -> bound {bound * 1e3:.0f} ms"
    )
    for part in ("data", "forward", "quantizer", "backward", "optimizer", "logging"):
        print(f"  {part:<10} {med[part] * 1e3:8.1f} ms  {med[part] / whole:6.1%}")
    print(
        f"  {'whole step':<10} {whole * 1e3:8.1f} ms -> {frames / whole:,.0f} frames/s, {bound / whole:.0%} of bound "
        f"(target 70%)"
    )
    print(
        f"bare step (forward + loss + backward, batch {args.batch} x {args.frames}): unpadded "
        f"{bare['unpadded'] * 1e3:.0f} ms ({bound / bare['unpadded']:.0%} of the bound), 2% of the frames "
        f"padded {bare['padded_2pct'] * 1e3:.0f} ms ({bare['padded_2pct'] / bare['unpadded']:.2f}x)"
        + (
            f", with the other engine ({engines_text(other_engine_name())}) {bare['other_engine'] * 1e3:.0f} ms "
            f"({bare['other_engine'] / bare['unpadded']:.2f}x)"
            if "other_engine" in bare
            else ""
        )
        + (
            f", the networks as torch's (B, C, N) modules {bare['torch_modules'] * 1e3:.0f} ms "
            f"({bare['torch_modules'] / bare['unpadded']:.2f}x)"
        )
        + (
            f", compiled ({backend}) {bare['compiled'] * 1e3:.0f} ms ({bound / bare['compiled']:.0%} of the "
            f"bound; compiling took {bare['compile_s']:.0f} s)"
            if backend
            else ""
        )
    )
    print(
        f"writing 21 scalars to TensorBoard every step costs {logs['StepScalars'] * 1e3:.1f} ms of host time "
        f"per step as the module does (StepScalars) against {logs['self.log'] * 1e3:.1f} ms through "
        f"Lightning's self.log_dict"
    )
    print(f"CPU: {cpu_model()}")
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "gemm_gflops": rate / 1e9,
                    "gemm_gflops_per_engine": {k: v / 1e9 for k, v in per_engine.items()},
                    "engine": cpu_gemm.engine(),
                    "step_gflops": step_flops / 1e9,
                    "bound_s": bound,
                    "parts_s": med,
                    "whole_s": whole,
                    "frames_per_s": frames / whole,
                    "of_bound": bound / whole,
                    "bare_step_s": bare,
                    "logging_21_scalars_s": logs,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
