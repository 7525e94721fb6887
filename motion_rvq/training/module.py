"""The LightningModule: RVQVAE + compute_rvq_loss, AdamW with warm-up, and the logging.

The model itself (motion_rvq.model) knows nothing of Lightning; everything about training
lives here and in the other modules of motion_rvq.training.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import asdict
from typing import Any

import lightning as L
import torch
from torch import Tensor

from datamodules.resident import PADDED  # a batch's host-set key: whether any frame is padding
from motion_rvq.config.schema import LossConfig, ModelConfig, OptimConfig, build, compile_backend
from motion_rvq.evaluator import EMBED_DIM
from motion_rvq.fid import FID_KEY, embedding_sums, frechet_distance, stats_from_sums
from motion_rvq.losses import compute_rvq_loss, weighted_loss
from motion_rvq.metrics import (
    MPJPE,
    frames_mask,
    joint_errors,
    normalisation_statistics,
    protocol_lengths,
    update_by_depth,
    update_joint_errors,
)
from motion_rvq.model import RVQVAE
from motion_rvq.model.quantizer import QuantizerStats, code_perplexity, code_usage
from motion_rvq.training.guard import LossGuard
from motion_rvq.training.scalars import StepScalars

log = logging.getLogger(__name__)

LOSS_TERMS = ("loss", "rec", "global", "vel", "commit")
# validation: each term's sum over the set and what it is a mean over (frames, frame pairs, latent steps)
VAL_TERMS = {"rec": "frames", "global": "frames", "vel": "pairs", "commit": "steps"}
# Logged with the validation scalars, Lightning takes it as their TensorBoard step (and then adds
# no `epoch` scalar): the optimizer steps done when they were measured, the number checkpoints and
# images carry too, and the step the training scalars are written at (StepScalars). Validation at
# step 5 is the model after 5 updates; so is train/loss at step 5.
LOG_STEP = "step"
# A validation batch's key (set on the host): its motions are those the evaluation protocol keeps.
PROTOCOL_KEPT = "protocol_kept"


def keep_protocol_motions(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch's motions that the evaluation protocol keeps (at least one protocol unit of
    frames), marked as filtered (PROTOCOL_KEPT); on the host for a CPU batch."""
    keep = protocol_lengths(batch["length"]) > 0
    kept = keep.tolist()
    out = {
        k: (v[keep] if isinstance(v, Tensor) else [n for n, k_ in zip(v, kept, strict=True) if k_])
        for k, v in batch.items()
        if isinstance(v, Tensor | list | tuple)
    }
    out |= {k: v for k, v in batch.items() if k not in out}
    out[PROTOCOL_KEPT] = True
    return out


def warmup_then(
    schedule: str,
    step: int,
    *,
    warmup_steps: int,
    total_steps: int,
    milestones: list[int],
    gamma: float,
    min_lr_ratio: float,
) -> float:
    """Learning-rate multiplier at `step`: linear warm-up over `warmup_steps`, then `schedule`.

    constant: 1; cosine: from 1 down to min_lr_ratio at total_steps; step: x gamma at each
    milestone (steps, as MoMask's 150k / 250k).
    """
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    if schedule == "cosine":
        span = max(total_steps - warmup_steps, 1)
        progress = min(max(step - warmup_steps, 0) / span, 1.0)
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
    if schedule == "step":
        return gamma ** sum(step >= m for m in milestones)
    raise ValueError(f"optim.schedule={schedule!r}: expected one of constant, cosine, step")


EVAL_MAX_LENGTH = 196  # the evaluator's longest motion (its max_motion_length)


def adamw(params: list[torch.nn.Parameter], **kwargs: Any) -> torch.optim.AdamW:
    """AdamW in its fused form where torch has one for the parameters' device (CPU from torch 2.4,
    CUDA): one kernel over every tensor, some 6x faster than the per-tensor loop on CPU."""
    try:
        return torch.optim.AdamW(params, fused=True, **kwargs)
    except (RuntimeError, ValueError, TypeError):
        return torch.optim.AdamW(params, **kwargs)


class RVQVAEModule(L.LightningModule):
    """Trains an `RVQVAE` on batches of the contract: motion (B, N, D), mask (B, N), length (B,).

    model, loss, optim: plain dicts (the Hydra groups of the same names), kept as the
    checkpoint's hyperparameters, so checkpoints hold primitives only. `mean`/`std` (D,) are the
    data's normalisation statistics, kept as buffers in every checkpoint. `data` (the resolved
    data config) and `data_name` (its group option) are kept too, so that eval and tokenize read
    the data a checkpoint was trained on wherever the checkpoint is copied. `num_examples`: the
    first validation motions kept for `ValidationMedia` to draw (callbacks.num_render_motions).

    `compile` (or `model["compile"]`, the config key `model.compile`): see `compile_backend`.
    The whole step (`_model_step`: encoder, quantizer, decoder and loss) is compiled as one
    function in `configure_model`; no module is wrapped, so state_dict keys, checkpoints and
    hyperparameters are the same with compile on or off.
    Under mixed precision the quantizer, the losses and the metrics run in float32.
    """

    def __init__(
        self,
        model: dict[str, Any],
        loss: dict[str, Any] | None = None,
        optim: dict[str, Any] | None = None,
        feature_dim: int | None = None,
        skeleton: str = "smpl22",
        fps: float = 20.0,
        mean: Tensor | None = None,
        std: Tensor | None = None,
        compile: bool | str = ModelConfig.compile,
        data: dict[str, Any] | None = None,
        data_name: str | None = None,
        num_examples: int = 4,
        evaluator: Any = None,
        fid_every_n_val: int = 1,
    ) -> None:
        super().__init__()
        model = dict(model)  # the saved model config builds an RVQVAE as it is: no `compile` in it
        compile = compile_backend(model.pop("compile", compile))
        # the same checkpoint with compile on or off, and whatever is drawn in TensorBoard; the
        # evaluator is the user's measuring instrument, never part of a checkpoint
        self.save_hyperparameters(
            ignore=["mean", "std", "compile", "num_examples", "evaluator", "fid_every_n_val"]
        )
        self.model = RVQVAE(**model)
        self.compile_backend = compile
        dim = feature_dim or self.model.input_dim
        self.loss_weights = asdict(build(LossConfig, loss or {}))
        self.optim_cfg = asdict(build(OptimConfig, optim or {}))
        self._has_statistics = mean is not None or std is not None  # else the datamodule's, at setup
        given = (mean, std) if self._has_statistics else (torch.zeros(dim), torch.ones(dim))
        stats = normalisation_statistics(*given, dim, f"RVQVAEModule (feature_dim={dim})")
        for name, value in zip(("mean", "std"), stats, strict=True):
            self.register_buffer(name, value)
        self._val: dict[str, Tensor] = {}
        self.val_histograms: dict[str, Tensor] = {}
        # (motion, recon, lengths, names) of the first val motions: tensors, but the names
        self.val_examples: tuple | None = None
        self.num_examples = int(num_examples)  # callbacks.num_render_motions: drawn after each validation
        # val/<key>: MPJPE, PA-MPJPE (per sequence, per frame) and the acceleration error, in mm
        self.val_errors = torch.nn.ModuleDict(joint_errors(dim))
        self.val_mpjpe_by_depth = torch.nn.ModuleList(MPJPE(dim) for _ in range(self.model.num_quantizers))
        self.last_validated_step: int | None = None
        # val/fid: a T2MEvaluator (motion_rvq.evaluator) held in a tuple, so that it stays out of the
        # state_dict and of DDP; FID every `fid_every_n_val` validations (counted in checkpoints)
        self._evaluator = () if evaluator is None else (evaluator,)
        self.fid_every_n_val = int(fid_every_n_val)
        self.validations = 0
        self._fid_now = False
        self._compiled_step = None
        self._graphs: set[tuple[bool, int | None]] = set()  # (training, depth) compiled so far
        self._last_loss: dict[str, Tensor] | None = None
        self._scalars = StepScalars()  # the training step's scalars, to the loggers
        self._loss_guard = LossGuard()  # a non-finite loss: the update skipped on the device, then a stop

    def configure_model(self) -> None:
        """Compile the whole step (`_model_step`: RVQVAE forward, quantizer and loss), once, in each
        process (after a spawn too). One graph, fullgraph, in a single process; under data
        parallelism the collectives run eagerly between graphs."""
        if self.compile_backend is None or self._compiled_step is not None:
            return
        from motion_rvq.config.schema import allow_recompiles  # beside compile_backend

        world = self._trainer.world_size if self._trainer is not None else 1
        allow_recompiles(4 * (self.model.num_quantizers + 1))
        options = {"fallback_random": True} if self.compile_backend == "inductor" else None  # eager's draws
        self._compiled_step = torch.compile(
            self._model_step, backend=self.compile_backend, fullgraph=world == 1, options=options
        )

    # ------------------------------------------------------------------ shared
    def _model_step(self, motion: Tensor, mask: Tensor | None, num_active: int | None):
        """motion (B, D, N), mask (B, N) -> (recon (B, D, N) float32, loss, its parts, the quantizer's
        per-layer code counts and restarts, the active depth): what `model.compile` compiles.
        Nothing in it reads a value back from the device."""
        out = self.model.reconstruct(motion, mask, num_active=num_active)
        recon = out.recon.float()  # bf16 under autocast: the losses and metrics in float32
        with torch.autocast(device_type=recon.device.type, enabled=False):
            total, parts = compute_rvq_loss(recon, motion.float(), out.commit, mask, **self.loss_weights)
        return recon, total, parts, out.stats.counts, out.stats.restarted, len(out.tokens)

    def _step_function(self):
        """The compiled step once the codebooks are initialised (their one-time initialisation
        is a host decision, taken eagerly on the first training batch), else the eager one."""
        if self._compiled_step is not None and self.model.quantizer.ready:
            return self._compiled_step
        return self._model_step

    def on_before_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """Host decisions about a batch, taken before it moves to the device (a batch already on
        the device, as resident data's, says so itself): whether it has padded frames (an
        unpadded training batch takes the unmasked path, torch's own batch norm), and, for
        validation, which motions the protocol keeps (those of at least one protocol unit)."""
        if not isinstance(batch, dict) or not isinstance(batch.get("mask"), Tensor):
            return batch
        if batch["mask"].device.type != "cpu":
            return batch
        if PADDED not in batch:
            batch[PADDED] = not bool(batch["mask"].all())
        validating = self._trainer is not None and (self.trainer.validating or self.trainer.sanity_checking)
        if validating and isinstance(batch.get("length"), Tensor) and PROTOCOL_KEPT not in batch:
            batch = keep_protocol_motions(batch)
        return batch

    def _forward(self, batch: dict[str, Any], lengths: Tensor | None = None):
        motion = batch["motion"].transpose(1, 2)  # (B, D, N)
        step = self._step_function()
        compiled = step is self._compiled_step  # (a bound method is a new object at each access)
        if lengths is not None:
            mask = frames_mask(lengths, motion.shape[-1])
        else:  # without the host's word, or compiled (one graph per depth, not two): the masked path
            mask = batch["mask"] if batch.get(PADDED, True) or compiled else None
        num_active = self.model.quantizer.draw_num_active() if self.model.training else None
        if compiled and (graph := (self.model.training, num_active)) not in self._graphs:
            self._graphs.add(graph)  # a first compile takes minutes on a CPU: said, not a frozen bar
            what = f"training at dropout depth {num_active}" if self.model.training else "validation"
            log.info(
                f"model.compile: compiling {what}, graph {len(self._graphs)} of {self.model.num_quantizers + 1}"
            )
        recon, total, parts, counts, restarted, active = step(motion, mask, num_active)
        return recon, QuantizerStats(list(counts), list(restarted)), active, total, parts, mask

    # ------------------------------------------------------------------ training
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        _, stats, active, total, parts, _ = self._forward(batch)
        self._last_loss = parts  # checked for finiteness before the optimizer step (training/guard.py)
        device = {f"train/{k}": parts[k] for k in LOSS_TERMS}
        for i, counts in enumerate(stats.counts):
            device[f"train/perplexity_q{i}"] = code_perplexity(counts)
            device[f"train/usage_q{i}"] = code_usage(counts)
        lr = self.optimizers().param_groups[0]["lr"] if self._trainer is not None else self.optim_cfg["lr"]
        host = {"train/active_quantizers": float(active), "train/lr": float(lr)}
        # no Lightning self.log per key (see training/scalars.py): one stacked record per step
        # nothing through self.log either: Lightning reads every progress-bar value back at every step
        self._scalars.record(self._trainer, self.global_step, device, host)
        return total

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self._scalars.due(self.trainer, self.global_step):
            self._scalars.flush(self.trainer, before=self.global_step)  # the steps whose update is done
            self._loss_guard.check(before=self.global_step)

    def on_train_end(self) -> None:
        self._scalars.flush(self.trainer)
        self._loss_guard.check()

    def on_before_optimizer_step(self, optimizer: Any) -> None:
        """A non-finite loss never reaches the weights: with the fused AdamW the update skips
        itself on the device and the run stops when the flag is next read (training/guard.py);
        otherwise the check is a host read here."""
        if self._last_loss is None:
            return
        precision = getattr(self._trainer, "precision_plugin", None)
        scaled = getattr(precision, "scaler", None) is not None  # 16-bit AMP: its GradScaler sets found_inf
        self._loss_guard.before_update(optimizer, self.global_step, self._last_loss, on_device=not scaled)

    def configure_optimizers(self):
        cfg = self.optim_cfg
        opt = adamw(
            list(self.parameters()), lr=cfg["lr"], betas=tuple(cfg["betas"]), weight_decay=cfg["weight_decay"]
        )
        total = self.trainer.max_steps if self.trainer.max_steps and self.trainer.max_steps > 0 else 1
        kwargs = dict(
            warmup_steps=int(cfg["warmup_steps"]),
            total_steps=int(total),
            milestones=[int(m) for m in cfg["milestones"]],
            gamma=float(cfg["gamma"]),
            min_lr_ratio=float(cfg["min_lr_ratio"]),
        )
        warmup_then(cfg["schedule"], 0, **kwargs)  # a bad schedule name fails here, before training
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_then(cfg["schedule"], s, **kwargs))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # ------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        self._loss_guard.check(before=self.global_step)  # no validation of a model past a non-finite step
        sanity = self._trainer is not None and self.trainer.sanity_checking
        self._fid_now = bool(self._evaluator) and not sanity and self.validations % self.fid_every_n_val == 0
        if self._fid_now:
            self._evaluator[0].to(self.device)
        self._val = self._zero_sums()
        for metric in (*self.val_errors.values(), *self.val_mpjpe_by_depth):
            metric.reset()

    def _zero_sums(self) -> dict[str, Tensor]:
        """Every sum that validation accumulates, at zero (float64). Every rank all-reduces the
        same tensors in the same order, also a rank that saw no batch."""
        zero = torch.zeros((), dtype=torch.float64, device=self.device)
        keys = [f"{k}_sum" for k in VAL_TERMS] + ["frames", "pairs", "steps"]
        sums = dict.fromkeys(keys, zero)
        codes = torch.zeros(self.model.quantizer.num_embeddings, dtype=torch.float64, device=self.device)
        sums |= {f"counts_q{i}": codes for i in range(self.model.num_quantizers)}
        if self._fid_now:  # the sufficient statistics of the embeddings: FID of the whole split
            dim = EMBED_DIM
            sums["fid_n"] = zero
            for part in ("truth", "recon"):
                sums[f"fid_{part}_s1"] = torch.zeros(dim, dtype=torch.float64, device=self.device)
                sums[f"fid_{part}_s2"] = torch.zeros(dim, dim, dtype=torch.float64, device=self.device)
        return sums

    def _accumulate_fid(self, motion: Tensor, recon: Tensor, lengths: Tensor) -> None:
        """The evaluator's embeddings of a batch's ground truth and reconstruction (each in the
        evaluator's normalisation, zero-padded to 196 frames as the evaluation loaders pad, each
        crop reconstructed alone as T2M-GPT does, lengths capped at the evaluator's 196 frames)."""
        evaluator = self._evaluator[0]
        lengths = lengths.clamp(max=EVAL_MAX_LENGTH)
        with torch.autocast(device_type=motion.device.type, enabled=False):
            for part, x in (("truth", motion), ("recon", recon)):
                raw = x.float() * self.std + self.mean
                embeddings = evaluator.embed(evaluator.inputs(raw, lengths, EVAL_MAX_LENGTH), lengths)
                s1, s2 = embedding_sums(embeddings)
                self._accumulate(f"fid_{part}_s1", s1)
                self._accumulate(f"fid_{part}_s2", s2)
        self._accumulate("fid_n", torch.tensor(float(len(lengths)), device=self.device))

    def _fid(self, totals: dict[str, Tensor]) -> Tensor | None:
        n = int(totals["fid_n"])
        if n < 2:
            return None
        truth = stats_from_sums(n, totals["fid_truth_s1"].cpu(), totals["fid_truth_s2"].cpu())
        recon = stats_from_sums(n, totals["fid_recon_s1"].cpu(), totals["fid_recon_s2"].cpu())
        return torch.tensor(frechet_distance(*truth, *recon), device=self.device)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._loss_guard.check(before=self.global_step)  # no checkpoint after a non-finite step
        checkpoint["fid_validations"] = self.validations
        if self._trainer is not None:  # a run resumed from this checkpoint has every step before it
            self._scalars.flush(self._trainer, before=self.global_step)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.validations = int(checkpoint.get("fid_validations", 0))
        self._has_statistics = True  # the checkpoint's mean/std

    def setup(self, stage: str) -> None:
        """Given no mean/std, the trainer's datamodule's (MotionDataModule has them once set up):
        the validation's joints and the checkpoint's tokenizer denormalise with them."""
        dm, dim = getattr(self._trainer, "datamodule", None), self.mean.numel()
        if not self._has_statistics and getattr(dm, "mean", None) is not None:
            where = f"{type(dm).__name__} (RVQVAEModule's feature_dim={dim})"
            mean, std = normalisation_statistics(dm.mean, dm.std, dim, where)
            self.mean.copy_(mean), self.std.copy_(std)
            self._has_statistics = True
        elif not self._has_statistics:
            warnings.warn("RVQVAEModule has no mean/std, nor the trainer's datamodule: the features are "
                          "taken as normalised already (mean 0, std 1)", stacklevel=2)  # fmt: skip

    def _accumulate(self, key: str, value: Tensor) -> None:
        self._val[key] = self._val[key] + value.detach().double()

    def _global_sums(self) -> dict[str, Tensor]:
        """The validation sums over every rank: one all-reduce of all of them packed together.

        With the datamodule's unpadded distributed sampler each motion is counted exactly once."""
        sums = self._val or self._zero_sums()
        if self.trainer.world_size == 1:
            return sums
        flat = torch.cat([v.reshape(-1) for v in sums.values()])
        flat = self.trainer.strategy.reduce(flat, reduce_op="sum")
        parts = torch.split(flat, [v.numel() for v in sums.values()])
        return {k: part.view_as(v) for (k, v), part in zip(sums.items(), parts, strict=True)}

    def validation_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        if not batch.get(PROTOCOL_KEPT):  # not filtered on the host: filter here (a device read)
            batch = keep_protocol_motions(batch)
        if batch["motion"].shape[0] == 0:
            return
        lengths = protocol_lengths(batch["length"])
        recon, stats, _, _, parts, mask = self._forward(batch, lengths)
        counts = {
            "frames": mask.sum(),
            "pairs": (mask[:, 1:] & mask[:, :-1]).sum(),
            "steps": mask[:, :: self.model.downsampling_ratio].sum(),  # real latent steps
        }
        for k, over in VAL_TERMS.items():  # a batch's mean x its count: sums that add up exactly
            self._accumulate(f"{k}_sum", parts[k] * counts[over])
        for k, v in counts.items():
            self._accumulate(k, v)
        motion = batch["motion"]
        if batch_idx == 0 and dataloader_idx == 0 and self.num_examples > 0:
            k = min(self.num_examples, motion.shape[0])
            self.val_examples = (
                motion[:k].detach(),
                recon[:k].transpose(1, 2).detach(),
                lengths[:k].detach(),  # read back by the media callback, after validation
                list(batch["name"][:k]),
            )
        update_joint_errors(
            self.val_errors.values(), recon.transpose(1, 2), motion, lengths, self.mean, self.std
        )
        if self._fid_now:
            self._accumulate_fid(motion, recon.transpose(1, 2), lengths)
        for i, counts in enumerate(stats.counts):
            self._accumulate(f"counts_q{i}", counts)
        update_by_depth(list(self.val_mpjpe_by_depth), self.model, motion, mask, lengths, self.mean, self.std)

    def on_validation_epoch_end(self) -> None:
        totals = self._global_sums()
        if not bool(totals["frames"] > 0):  # the same decision on every rank: the totals are global
            return
        logs = {f"val/{k}": totals[f"{k}_sum"] / totals[over].clamp_min(1) for k, over in VAL_TERMS.items()}
        terms = (logs["val/rec"], logs["val/global"], logs["val/vel"], logs["val/commit"])
        logs["val/loss"] = weighted_loss(
            *terms, **self.loss_weights
        )  # the objective on the whole set at once
        for key, metric in self.val_errors.items():
            logs[f"val/{key}"] = metric.compute()
        for k, metric in enumerate(self.val_mpjpe_by_depth, start=1):
            logs[f"val/mpjpe_mm_depth{k}"] = metric.compute()
        histograms = {}
        for i in range(self.model.num_quantizers):
            counts = totals[f"counts_q{i}"]
            logs[f"val/perplexity_q{i}"] = code_perplexity(counts)
            logs[f"val/usage_q{i}"] = code_usage(counts)
            logs[f"val/dead_codes_q{i}"] = (counts == 0).sum().double()
            histograms[f"val/code_usage_q{i}"] = counts
        if self._fid_now:
            fid = self._fid(totals)
            if fid is not None:
                logs[FID_KEY] = fid
        if not (self._trainer is not None and self.trainer.sanity_checking):
            self.validations += 1
        logs[LOG_STEP] = torch.tensor(float(self.global_step), device=self.device)
        # already summed over ranks above: the sync only averages equal values (and keeps Lightning quiet)
        self.log_dict({k: v.float() for k, v in logs.items()}, on_step=False, on_epoch=True, sync_dist=True)
        self.val_histograms = histograms
        self.last_validated_step = self.global_step
