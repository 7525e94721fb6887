"""TensorBoard media after each validation: per-layer code-usage histograms and skeletons."""

from __future__ import annotations

import warnings

import lightning as L
import numpy as np
import torch

from motion_rvq.features import recover_joints
from motion_rvq.metrics import denormalize
from motion_rvq.render import draw_comparison


class ValidationMedia(L.Callback):
    """Histograms of code usage per layer, and ground truth beside reconstruction for the first
    validation motions that the module keeps (`num_examples`, the config's
    callbacks.num_render_motions; the same ones every time), at the step the validation scalars
    and checkpoints carry (optimizer steps done)."""

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero or trainer.logger is None:
            return
        writer = getattr(trainer.logger, "experiment", None)
        if writer is None or not hasattr(writer, "add_histogram_raw"):
            return
        step = trainer.global_step
        for tag, counts in getattr(pl_module, "val_histograms", {}).items():
            counts = counts.double().cpu().numpy()
            index = np.arange(len(counts), dtype=np.float64)
            writer.add_histogram_raw(
                tag,
                min=0.0,
                max=float(len(counts) - 1),
                num=float(counts.sum()),
                sum=float((index * counts).sum()),
                sum_squares=float((index**2 * counts).sum()),
                bucket_limits=(index + 0.5).tolist(),
                bucket_counts=counts.tolist(),
                global_step=step,
            )
        examples = getattr(pl_module, "val_examples", None)
        if examples:
            motion, recon, lengths, names = examples
            lengths = lengths.tolist()  # (k,) tensor: read back here, after validation
            shown = range(len(lengths))
            mean, std = pl_module.mean.cpu(), pl_module.std.cpu()
            gt = [
                recover_joints(denormalize(motion[i, : lengths[i]].float().cpu(), mean, std)).numpy()
                for i in shown
            ]
            rec = [
                recover_joints(denormalize(recon[i, : lengths[i]].float().cpu(), mean, std)).numpy()
                for i in shown
            ]
            skeleton = str(getattr(pl_module, "hparams", {}).get("skeleton", "smpl22"))
            if not all(np.isfinite(joints).all() for joints in rec):  # a diverging run: nothing to draw
                warnings.warn(
                    f"val/skeletons at step {step}: the reconstruction is not finite; no picture",
                    stacklevel=1,
                )
                return
            with torch.no_grad():
                image = draw_comparison(gt, rec, skeleton=skeleton, names=list(names)[: len(gt)])
            writer.add_image("val/skeletons", image, step, dataformats="HWC")
