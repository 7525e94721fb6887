"""Reconstruction metrics by the published tokenizer protocol (MoMask's and T2M-GPT's evaluation),
and the errors MotionGPT's reconstruction table reports beside it.

Every error de-normalises both motions, recovers their joints and averages over the real frames
only (lengths already cropped to a multiple of 4, `UNIT`, by the caller):
- MPJPE: subtract the root joint per frame, L2 per joint, mean over joints, frame-weighted mean
  over the set.
- PA-MPJPE: L2 per joint after the similarity transform (rotation, translation, uniform scale)
  that best fits the predicted joints onto the true ones (`similarity_transform`), mean over
  joints, frame-weighted mean: one transform per sequence over all its frames' global joints
  (`pa_mpjpe_mm`), or one per frame, as MotionGPT aligns (`pa_mpjpe_frame_mm`).
- acceleration error: L2 between the second differences p[t-1] - 2 p[t] + p[t+1] of the global
  joints, mean over joints, mean over the frame triples whose three frames are real (mm / frame^2).
Each is a torchmetrics `Metric` that keeps float64 sums, so that batches and ranks add up exactly
(`dist_reduce_fx="sum"`); validation and motion-rvq-eval both measure with `joint_errors`. The
joints are in the dataset's unit (`mm_per_unit`: metres for HumanML3D, millimetres for KIT-ML).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from functools import partial

import torch
from torch import Tensor
from torchmetrics import Metric

from motion_rvq.features import layout_for_dim, recover_joints
from motion_rvq.features.skeleton import SKELETONS

UNIT = 4  # the protocol's length multiple (the model's 4x temporal downsampling)


def bits_per_second(num_quantizers: int, num_embeddings: int, fps: float, downsampling_ratio: int) -> float:
    """The tokens' rate: each of the layers spends log2(codebook size) bits per latent step, and a
    latent step covers `downsampling_ratio` frames at `fps`."""
    return num_quantizers * math.log2(num_embeddings) * fps / downsampling_ratio


def protocol_lengths(lengths: Tensor) -> Tensor:
    """Lengths rounded down to a multiple of `UNIT` (the protocol's crop)."""
    return torch.div(lengths, UNIT, rounding_mode="floor") * UNIT


def frames_mask(lengths: Tensor, num_frames: int) -> Tensor:
    """(B,) lengths -> (B, N) bool, True at frames t < length."""
    return torch.arange(num_frames, device=lengths.device)[None, :] < lengths[:, None]


def denormalize(features: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """(..., D) normalised features -> raw features."""
    return features * std + mean


def normalisation_statistics(mean: object, std: object, dim: int, source: str) -> tuple[Tensor, Tensor]:
    """(mean, std) as (dim,) float32 copies, checked: x = normalised * std + mean; `source` names
    them in errors."""
    stats = []
    for name, value in (("mean", mean), ("std", std)):
        if value is None:
            raise ValueError(f"{source}: no {name}: expected both mean and std (the data's)")
        t = torch.as_tensor(value).detach().float().cpu().clone()
        if (
            tuple(t.shape) != (dim,)
            or not bool(torch.isfinite(t).all())
            or (name == "std" and not bool((t > 0).all()))
        ):
            rule = "finite and > 0" if name == "std" else "finite"
            raise ValueError(f"{source}: {name} has shape {tuple(t.shape)}: expected ({dim},) values, {rule}")
        stats.append(t)
    return stats[0], stats[1]


def features_to_joints(features: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Normalised (B, N, D) features -> global joints (B, N, J, 3) float32, in the data's unit."""
    return recover_joints(denormalize(features.float(), mean, std))


def mm_per_unit(feature_dim: int) -> float:
    """Millimetres per unit of the joints recovered from `feature_dim` features: 1000 for SMPL-22
    (263, HumanML3D's metres), 1 for KIT-21 (251, KIT-ML's millimetres); a layout of another joint
    count is taken as metres, as the HumanML3D pipeline writes them."""
    num_joints = layout_for_dim(feature_dim).num_joints
    units = {s.num_joints: s.mm_per_unit for s in SKELETONS.values()}
    return float(units.get(num_joints, 1000.0))


# --------------------------------------------------------------------------- Procrustes
def similarity_transform(
    source: Tensor, target: Tensor, weights: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """The similarity transform x -> s R x + t that best fits `source` onto `target` (least squares,
    Umeyama 1991), over point sets (..., P, 3) with optional point weights (..., P) >= 0.

    Returns scale (...,), rotation (..., 3, 3) and translation (..., 3). R is a proper rotation
    (det +1): a fit that would need a reflection flips the axis of the smallest singular value.
    Degenerate sets never give NaN: a source collapsed to one point (zero variance) gets scale 0,
    and so maps onto the target's centroid; a set of zero total weight maps onto the origin. A
    non-finite set gets a NaN scale (the SVD is never asked to fail on it).
    """
    tiny = torch.finfo(source.dtype).tiny
    if weights is None:
        mu_x, mu_y = source.mean(-2), target.mean(-2)
        xc, yc = source - mu_x[..., None, :], target - mu_y[..., None, :]
        var_x = (xc * xc).sum((-2, -1)) / source.shape[-2]
        cov = yc.transpose(-1, -2) @ xc / source.shape[-2]  # (..., 3, 3): mean of yc xc^T
    else:
        w = weights.to(source.dtype)[..., None]  # (..., P, 1)
        total = w.sum(-2).clamp_min(tiny)  # (..., 1)
        mu_x, mu_y = (w * source).sum(-2) / total, (w * target).sum(-2) / total
        xc, yc = source - mu_x[..., None, :], target - mu_y[..., None, :]
        wxc = w * xc
        var_x = (wxc * xc).sum((-2, -1)) / total[..., 0]
        cov = yc.transpose(-1, -2) @ wxc / total[..., None]
    finite = torch.isfinite(cov).all(-1).all(-1)  # the SVD refuses NaN; such a fit stays NaN below
    u, sv, vh = torch.linalg.svd(torch.where(finite[..., None, None], cov, torch.zeros_like(cov)))
    flip = torch.linalg.det(u) * torch.linalg.det(vh) < 0
    signs = torch.ones_like(sv)
    signs[..., -1] = torch.where(flip, -1.0, 1.0).to(sv.dtype)
    rotation = (u * signs[..., None, :]) @ vh
    scale = (sv * signs).sum(-1) / var_x.clamp_min(tiny)
    scale = torch.where(finite, scale, torch.full_like(scale, math.nan))
    translation = mu_y - scale[..., None] * (rotation @ mu_x[..., None])[..., 0]
    return scale, rotation, translation


def align_similarity(source: Tensor, target: Tensor, weights: Tensor | None = None) -> Tensor:
    """`source` (..., P, 3) moved by its best similarity transform onto `target` (see
    `similarity_transform`)."""
    scale, rotation, translation = similarity_transform(source, target, weights)
    return scale[..., None, None] * (source @ rotation.transpose(-1, -2)) + translation[..., None, :]


# --------------------------------------------------------------------------- sums
def mpjpe_sums(joints_pred: Tensor, joints_true: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """Sum over real frames of the per-frame root-relative MPJPE (data units), and the frame count.

    joints: (B, N, J, 3) (`features_to_joints`); lengths (B,) already cropped as the protocol
    wants (see `protocol_lengths`). Frames at or past a motion's length count for nothing.
    """
    rel_pred = joints_pred - joints_pred[..., :1, :]
    rel_true = joints_true - joints_true[..., :1, :]
    per_frame = (rel_pred - rel_true).norm(dim=-1).mean(dim=-1)  # (B, N)
    real = frames_mask(lengths, joints_pred.shape[1])
    return (per_frame * real).sum(), real.sum()


def _real_joints(joints: Tensor, real: Tensor) -> Tensor:
    """(B, N, J, 3) in float64, zero at padded frames (whatever they held: never in a fit or sum)."""
    return torch.where(real[..., None, None], joints.double(), 0.0)


def pa_mpjpe_sums(
    joints_pred: Tensor, joints_true: Tensor, lengths: Tensor, per_frame: bool = False
) -> tuple[Tensor, Tensor]:
    """Sum over real frames of the per-frame MPJPE after Procrustes alignment (data units, float64),
    and the frame count. One similarity transform per sequence, fitted on all its real frames'
    global joints; `per_frame`: one per frame, fitted on that frame's joints."""
    real = frames_mask(lengths, joints_pred.shape[1])
    if per_frame:  # the real frames alone, (F, J, 3)
        pred, true = joints_pred[real].double(), joints_true[real].double()
        return (align_similarity(pred, true) - true).norm(dim=-1).mean(dim=-1).sum(), real.sum()
    pred, true = _real_joints(joints_pred, real), _real_joints(joints_true, real)
    b, n, j, _ = pred.shape
    weights = real[..., None].expand(b, n, j).reshape(b, n * j)
    aligned = align_similarity(pred.reshape(b, n * j, 3), true.reshape(b, n * j, 3), weights)
    per_frame_error = (aligned.reshape(b, n, j, 3) - true).norm(dim=-1).mean(dim=-1)  # (B, N)
    return torch.where(real, per_frame_error, 0.0).sum(), real.sum()


def accel_sums(joints_pred: Tensor, joints_true: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    """Sum over real frame triples (t-1, t, t+1) of the mean over joints of the L2 between the second
    differences of the global joints (data units per frame^2, float64), and the triple count."""
    real = frames_mask(lengths, joints_pred.shape[1])
    triples = real[:, :-2] & real[:, 1:-1] & real[:, 2:]  # (B, N - 2)
    diff = _real_joints(joints_pred, real) - _real_joints(joints_true, real)
    accel = diff[:, :-2] - 2 * diff[:, 1:-1] + diff[:, 2:]
    per_triple = accel.norm(dim=-1).mean(dim=-1)
    return torch.where(triples, per_triple, 0.0).sum(), triples.sum()


# --------------------------------------------------------------------------- metrics
class JointError(Metric):
    """A joint error in millimetres: a float64 sum of errors in the data's unit over `count` items
    (frames, or frame triples), that Lightning's or torch.distributed's ranks add up
    (`dist_reduce_fx="sum"`). feature_dim gives the unit (`mm_per_unit`).

    update(pred, target, lengths, mean, std): normalised (B, N, D) features, lengths (B,);
    `joints` = (pred joints, target joints) already recovered from them (`features_to_joints`)
    lets several metrics share one recovery (`update_joint_errors`)."""

    full_state_update = False

    def __init__(self, feature_dim: int) -> None:
        super().__init__()
        self.mm_per_unit = mm_per_unit(feature_dim)
        self.add_state("error", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def sums(self, joints_pred: Tensor, joints_true: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """(error sum, count) of one batch of joints (B, N, J, 3)."""
        raise NotImplementedError

    def update(
        self, pred: Tensor, target: Tensor, lengths: Tensor, mean: Tensor, std: Tensor,
        joints: tuple[Tensor, Tensor] | None = None,
    ) -> None:  # fmt: skip
        if joints is None:
            joints = features_to_joints(pred, mean, std), features_to_joints(target, mean, std)
        error, count = self.sums(*joints, lengths)
        self.error += error.detach().double()
        self.count += count.double()

    def compute(self) -> Tensor:
        return self.mm_per_unit * self.error / self.count.clamp_min(1)


class MPJPE(JointError):
    """Root-relative MPJPE in millimetres over every frame it was given (`mpjpe_sums`)."""

    def sums(self, joints_pred: Tensor, joints_true: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        return mpjpe_sums(joints_pred, joints_true, lengths)


class PAMPJPE(JointError):
    """MPJPE after Procrustes alignment, in millimetres (`pa_mpjpe_sums`): one similarity transform
    per sequence, or per frame with `per_frame`."""

    def __init__(self, feature_dim: int, per_frame: bool = False) -> None:
        super().__init__(feature_dim)
        self.per_frame = bool(per_frame)

    def sums(self, joints_pred: Tensor, joints_true: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        return pa_mpjpe_sums(joints_pred, joints_true, lengths, self.per_frame)


class AccelError(JointError):
    """Acceleration error in millimetres per frame^2 (`accel_sums`), over real frame triples."""

    def sums(self, joints_pred: Tensor, joints_true: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        return accel_sums(joints_pred, joints_true, lengths)


# The joint errors reported together, by their key in eval.json (`val/<key>` in validation).
JOINT_ERRORS: dict[str, Callable[[int], JointError]] = {
    "mpjpe_mm": MPJPE,
    "pa_mpjpe_mm": PAMPJPE,
    "pa_mpjpe_frame_mm": partial(PAMPJPE, per_frame=True),
    "accel_error_mm": AccelError,
}


def joint_errors(feature_dim: int) -> dict[str, JointError]:
    """A fresh metric for each of `JOINT_ERRORS`, for `feature_dim` features."""
    return {key: make(feature_dim) for key, make in JOINT_ERRORS.items()}


def update_joint_errors(
    metrics: Iterable[JointError], pred: Tensor, target: Tensor, lengths: Tensor, mean: Tensor, std: Tensor
) -> None:
    """Update every metric with one batch (normalised (B, N, D)), the joints recovered once."""
    joints = features_to_joints(pred, mean, std), features_to_joints(target, mean, std)
    for metric in metrics:
        metric.update(pred, target, lengths, mean, std, joints=joints)


def update_by_depth(
    metrics: list[MPJPE], model: torch.nn.Module, motion: Tensor, mask: Tensor | None, lengths: Tensor,
    mean: Tensor, std: Tensor,
) -> list[Tensor]:  # fmt: skip
    """The rate-distortion curve: `motion` (B, N, D) decoded from the tokens of its first k
    layers into `metrics[k - 1]`, for every k. Returns the tokens (one (B, n) per layer)."""
    tokens = model.encode_to_tokens(motion.transpose(1, 2), mask)
    truth = features_to_joints(motion, mean, std)  # once, for every depth
    for k, metric in enumerate(metrics, start=1):
        recon = model.decode_from_tokens(tokens[:k], check_values=False)  # tokens it just made: no read
        recon = recon[..., : motion.shape[1]].transpose(1, 2)
        metric.update(recon, motion, lengths, mean, std, joints=(features_to_joints(recon, mean, std), truth))
    return tokens
