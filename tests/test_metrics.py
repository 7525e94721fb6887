"""The joint errors of motion_rvq.metrics: MPJPE, PA-MPJPE per sequence and per frame and the
acceleration error, against closed forms and a numpy Kabsch fit; masking, additivity across
batches, and the units (HumanML3D's metres, KIT-ML's millimetres) through eval and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from motion_rvq.metrics import (
    JOINT_ERRORS,
    accel_sums,
    align_similarity,
    joint_errors,
    mm_per_unit,
    mpjpe_sums,
    pa_mpjpe_sums,
    similarity_transform,
)


def walking_joints(batch: int = 2, frames: int = 24, joints: int = 22, seed: int = 0) -> torch.Tensor:
    """Global joints (B, N, J, 3) float64 in metres: a rigid-ish body drifting along a path, limbs wobbling."""
    g = torch.Generator().manual_seed(seed)
    body = torch.randn(batch, 1, joints, 3, generator=g, dtype=torch.float64) * 0.3
    path = torch.cumsum(torch.randn(batch, frames, 1, 3, generator=g, dtype=torch.float64) * 0.05, dim=1)
    t = torch.arange(frames, dtype=torch.float64)[None, :, None, None]
    phase = torch.rand(batch, 1, joints, 3, generator=g, dtype=torch.float64) * 6.28
    return body + path + 0.05 * torch.sin(0.3 * t + phase)


def random_rotation(g: torch.Generator, *shape: int) -> torch.Tensor:
    """Proper rotations (*shape, 3, 3)."""
    q, _ = torch.linalg.qr(torch.randn(*shape, 3, 3, generator=g, dtype=torch.float64))
    return q * torch.linalg.det(q)[..., None, None]


def mean_error(sums: tuple[torch.Tensor, torch.Tensor]) -> float:
    error, count = sums
    return float(error / count)


def full_lengths(joints: torch.Tensor) -> torch.Tensor:
    return torch.full((joints.shape[0],), joints.shape[1])


# --------------------------------------------------------------------------- Procrustes
def test_similarity_transform_recovers_a_known_similarity_also_among_zero_weight_points():
    g = torch.Generator().manual_seed(1)
    source = torch.randn(4, 30, 3, generator=g, dtype=torch.float64)
    rotation = random_rotation(g, 4)
    scale = torch.tensor([0.5, 1.0, 2.0, 3.7], dtype=torch.float64)
    shift = torch.randn(4, 3, generator=g, dtype=torch.float64) * 5
    target = scale[:, None, None] * source @ rotation.transpose(-1, -2) + shift[:, None, :]
    s, r, t = similarity_transform(source, target)
    torch.testing.assert_close(s, scale, rtol=0, atol=1e-12)
    torch.testing.assert_close(r, rotation, rtol=0, atol=1e-12)
    torch.testing.assert_close(t, shift, rtol=0, atol=1e-12)
    junk = torch.randn(4, 7, 3, generator=g, dtype=torch.float64) * 100
    weights = torch.cat([torch.ones(4, 30), torch.zeros(4, 7)], dim=1)
    s2, r2, t2 = similarity_transform(torch.cat([source, junk], 1), torch.cat([target, -junk], 1), weights)
    for got, want in ((s2, scale), (r2, rotation), (t2, shift)):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-11)


def kabsch(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The proper rotation R minimising |R x_i - y_i| over centred point sets (P, 3), by numpy's SVD
    of the cross-covariance with the reflection fix (Kabsch 1976)."""
    u, _, vt = np.linalg.svd(y.T @ x)
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    return u @ fix @ vt


def test_a_mirror_image_is_fitted_with_a_proper_rotation_the_same_as_kabsch():
    g = torch.Generator().manual_seed(2)
    source = torch.randn(40, 3, generator=g, dtype=torch.float64) * torch.tensor([3.0, 1.0, 0.3])
    target = source * torch.tensor([-1.0, 1.0, 1.0])  # a reflection: no rotation gets there
    _, rotation, _ = similarity_transform(source, target)
    assert float(torch.linalg.det(rotation)) == pytest.approx(1.0, abs=1e-12)
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-12)
    xc, yc = (source - source.mean(0)).numpy(), (target - target.mean(0)).numpy()
    np.testing.assert_allclose(rotation.numpy(), kabsch(xc, yc), atol=1e-9)
    assert float((align_similarity(source, target) - target).norm(dim=-1).mean()) > 0.1


def test_a_rotated_scaled_translated_copy_has_zero_pa_mpjpe_but_not_zero_mpjpe():
    g = torch.Generator().manual_seed(3)
    true = walking_joints()
    rotation, shift = random_rotation(g, 2), torch.tensor([[1.0, -2.0, 0.5], [4.0, 0.0, -3.0]])
    pred = 1.3 * true @ rotation[:, None].transpose(-1, -2) + shift[:, None, None].double()
    lengths = full_lengths(true)
    assert mean_error(pa_mpjpe_sums(pred, true, lengths)) < 1e-12
    assert mean_error(pa_mpjpe_sums(pred, true, lengths, per_frame=True)) < 1e-12
    assert mean_error(mpjpe_sums(pred, true, lengths)) > 0.05  # metres: root-relative MPJPE sees it all
    # a transform of its own for every frame: only the per-frame alignment undoes it
    per_frame = random_rotation(g, 2, 24)
    moved = true @ per_frame.transpose(-1, -2) + torch.randn(2, 24, 1, 3, generator=g, dtype=torch.float64)
    assert mean_error(pa_mpjpe_sums(moved, true, lengths, per_frame=True)) < 1e-12
    assert mean_error(pa_mpjpe_sums(moved, true, lengths)) > 0.05


def test_degenerate_point_sets_give_finite_errors():
    true = walking_joints(batch=1, frames=8)
    lengths = full_lengths(true)
    collapsed = torch.zeros_like(true) + 2.0  # every predicted joint in one point: zero variance
    # the best fit of a point is the target's centroid: the error is the mean distance to it
    frame_centroid = true.mean(-2, keepdim=True)
    expected_frame = float((true - frame_centroid).norm(dim=-1).mean())
    assert mean_error(pa_mpjpe_sums(collapsed, true, lengths, per_frame=True)) == pytest.approx(
        expected_frame
    )
    sequence_centroid = true.mean((1, 2), keepdim=True)
    expected_sequence = float((true - sequence_centroid).norm(dim=-1).mean())
    assert mean_error(pa_mpjpe_sums(collapsed, true, lengths)) == pytest.approx(expected_sequence)
    assert mean_error(pa_mpjpe_sums(collapsed, collapsed, lengths)) == 0.0
    assert mean_error(pa_mpjpe_sums(collapsed, collapsed, lengths, per_frame=True)) == 0.0
    # a motion of no real frame is no point set at all: nothing counted, no NaN
    for per_frame in (False, True):
        error, count = pa_mpjpe_sums(true, collapsed, torch.tensor([0]), per_frame)
        assert float(error) == 0.0 and int(count) == 0
    features = torch.randn(2, 8, 263)
    nothing = computed(features, features + 1, torch.tensor([0, 0]), torch.zeros(263), torch.ones(263))
    assert nothing == dict.fromkeys(JOINT_ERRORS, 0.0)  # no real frame: 0, not 0 / 0


def test_a_nan_prediction_gives_nan_not_an_svd_failure():
    true = walking_joints(batch=2, frames=8)
    pred = true.clone()
    pred[1, 3, 5, 0] = math.nan
    for per_frame in (False, True):
        error, _ = pa_mpjpe_sums(pred, true, full_lengths(true), per_frame)
        assert math.isnan(float(error))


# --------------------------------------------------------------------------- acceleration
def test_a_constant_velocity_offset_has_zero_acceleration_error():
    g = torch.Generator().manual_seed(4)
    true = walking_joints(frames=20)
    offset = torch.randn(2, 1, 22, 3, generator=g, dtype=torch.float64)
    velocity = torch.randn(2, 1, 22, 3, generator=g, dtype=torch.float64) * 0.1
    pred = true + offset + velocity * torch.arange(20, dtype=torch.float64)[None, :, None, None]
    lengths = torch.tensor([20, 13])
    error, triples = accel_sums(pred, true, lengths)
    assert int(triples) == 18 + 11 and float(error) / int(triples) < 1e-12
    assert mean_error(mpjpe_sums(pred, true, lengths)) > 0.1


def test_a_one_frame_bump_gives_the_closed_form_acceleration_error():
    g = torch.Generator().manual_seed(5)
    true = walking_joints(batch=1, frames=16)
    bump = torch.randn(22, 3, generator=g, dtype=torch.float64)
    pred = true.clone()
    pred[0, 7] += bump
    # the second difference changes by +bump, -2 bump, +bump at the triples centred on 6, 7, 8
    expected = 4 * float(bump.norm(dim=-1).mean()) / (12 - 2)
    error, triples = accel_sums(pred, true, torch.tensor([12]))
    assert int(triples) == 10 and float(error) / 10 == pytest.approx(expected, rel=1e-12)


# --------------------------------------------------------------------------- the Metric objects
def smooth_features(batch: int, frames: int, dim: int = 263, seed: int = 0) -> torch.Tensor:
    """Normalised (B, N, D) features that recover to moving, finite joints (mean 0, std 1)."""
    g = torch.Generator().manual_seed(seed)
    walk = torch.cumsum(torch.randn(batch, frames, dim, generator=g) * 0.02, dim=1)
    return walk + torch.randn(batch, 1, dim, generator=g) * 0.3


@pytest.fixture(scope="module")
def batch():
    """(pred, target, lengths, mean, std): a reconstruction and its target, lengths cropped to 4."""
    target = smooth_features(4, 32, seed=6)
    pred = target + 0.05 * smooth_features(4, 32, seed=7)
    return pred, target, torch.tensor([32, 20, 12, 28]), torch.zeros(263), torch.ones(263)


def updated(pred, target, lengths, mean, std) -> dict:
    metrics = joint_errors(pred.shape[-1])
    for metric in metrics.values():
        metric.update(pred, target, lengths, mean, std)
    return metrics


def computed(*batch) -> dict[str, float]:
    return {key: float(metric.compute()) for key, metric in updated(*batch).items()}


def test_frames_past_the_lengths_change_nothing(batch):
    pred, target, lengths, mean, std = batch
    base = computed(pred, target, lengths, mean, std)
    assert set(base) == set(JOINT_ERRORS) and all(v > 0 for v in base.values())
    g = torch.Generator().manual_seed(8)
    past = torch.arange(44)[None, :, None] >= lengths[:, None, None]  # 12 frames more than the batch had
    padded = [
        torch.where(past, torch.randn(4, 44, 263, generator=g) * 50, torch.cat([x, x[:, :12]], dim=1))
        for x in (pred, target)
    ]
    assert computed(*padded, lengths, mean, std) == pytest.approx(base, rel=1e-12)


def test_each_motion_alone_weighs_in_by_its_frames(batch):
    pred, target, lengths, mean, std = batch
    together = updated(pred, target, lengths, mean, std)
    alone = [
        updated(pred[i : i + 1, :n], target[i : i + 1, :n], lengths[i : i + 1], mean, std)
        for i, n in enumerate(lengths.tolist())
    ]  # each cut at its length, a batch of its own
    for key, metric in together.items():
        counts = [float(a[key].count) for a in alone]
        mean_alone = sum(float(a[key].compute()) * c for a, c in zip(alone, counts, strict=True)) / sum(
            counts
        )
        assert float(metric.compute()) == pytest.approx(mean_alone, rel=1e-6), key  # float32 joints


def test_two_halves_add_up_to_one_update(batch):
    pred, target, lengths, mean, std = batch
    whole = updated(pred, target, lengths, mean, std)
    first, second = (
        updated(pred[rows], target[rows], lengths[rows], mean, std) for rows in (slice(0, 1), slice(1, 4))
    )
    for key, metric in whole.items():
        a, b = first[key], second[key]
        assert a.error.dtype == a.count.dtype == torch.float64
        torch.testing.assert_close(a.error + b.error, metric.error, rtol=1e-12, atol=0)
        assert float(a.count + b.count) == float(metric.count)
        a.merge_state(b)  # the states' dist_reduce_fx, as the ranks' all-reduce applies it
        assert float(a.compute()) == pytest.approx(float(metric.compute()), rel=1e-12), key
    assert int(whole["mpjpe_mm"].count) == 32 + 20 + 12 + 28
    assert int(whole["accel_error_mm"].count) == 30 + 18 + 10 + 26


def test_the_unit_follows_the_feature_layout():
    assert mm_per_unit(263) == 1000.0  # HumanML3D: metres
    assert mm_per_unit(251) == 1.0  # KIT-ML: millimetres
    assert mm_per_unit(23) == 1000.0  # another joint count: metres, as the HumanML3D pipeline writes them
    with pytest.raises(ValueError, match="feature dim 12"):
        mm_per_unit(12)


# --------------------------------------------------------------------------- units through eval and validation
def reference_errors(recon: list[np.ndarray], true: list[np.ndarray]) -> dict[str, float]:
    """The four errors in the joints' own unit, per motion in numpy, PA by a numpy Kabsch fit."""
    from motion_rvq.features import recover_joints

    def pa(x: np.ndarray, y: np.ndarray) -> np.ndarray:  # (P, 3) each -> per-point error after the fit
        xc, yc = x - x.mean(0), y - y.mean(0)
        turned = xc @ kabsch(xc, yc).T
        scale = (yc * turned).sum() / (xc * xc).sum()
        return np.linalg.norm(scale * turned - yc, axis=-1)

    sums = dict.fromkeys(JOINT_ERRORS, 0.0)
    frames = triples = 0
    for r, t in zip(recon, true, strict=True):
        p, g = recover_joints(r.astype(np.float64)), recover_joints(t.astype(np.float64))
        n, j = p.shape[:2]
        rel = (p - p[:, :1]) - (g - g[:, :1])
        sums["mpjpe_mm"] += np.linalg.norm(rel, axis=-1).mean(-1).sum()
        sums["pa_mpjpe_mm"] += pa(p.reshape(-1, 3), g.reshape(-1, 3)).reshape(n, j).mean(-1).sum()
        sums["pa_mpjpe_frame_mm"] += sum(pa(p[f], g[f]).mean() for f in range(n))
        accel = (p[:-2] - 2 * p[1:-1] + p[2:]) - (g[:-2] - 2 * g[1:-1] + g[2:])
        sums["accel_error_mm"] += np.linalg.norm(accel, axis=-1).mean(-1).sum()
        frames, triples = frames + n, triples + n - 2
    return {k: v / (triples if k == "accel_error_mm" else frames) for k, v in sums.items()}


@pytest.fixture(scope="module", params=["kit21", "smpl22"])
def layout_dir(request, tmp_path_factory):
    """(skeleton, data dir, unit in mm): a HumanML3D-layout directory of walking bodies, KIT-ML's in
    millimetres (251 dims) or HumanML3D's in metres (263)."""
    from test_features import make_kit_motion, make_smpl_motion

    from motion_rvq.features import joints_to_features

    skeleton = request.param
    make, mm = (make_kit_motion, 1.0) if skeleton == "kit21" else (make_smpl_motion, 1000.0)
    root = tmp_path_factory.mktemp(skeleton)
    (root / "new_joint_vecs").mkdir()
    frames = {"train": [61, 57, 49, 65], "val": [61, 47, 54]}  # val: 60, 46 -> 44, 53 -> 52 frames
    seed = 0
    for split, lengths in frames.items():
        names = []
        for n in lengths:
            joints = make(seed=seed, frames=n) * (1000.0 / mm)  # metres -> the dataset's unit
            names.append(f"{split}_{seed}")
            np.save(root / "new_joint_vecs" / f"{names[-1]}.npy", joints_to_features(joints, skeleton))
            seed += 1
        (root / f"{split}.txt").write_text("\n".join(names) + "\n")
    (root / "test.txt").write_text("val_4\n")
    return skeleton, root, mm


@pytest.mark.filterwarnings("ignore:.*isinstance.treespec")
def test_errors_are_in_millimetres_for_kit_and_humanml3d_in_eval_and_validation(layout_dir):
    import lightning as L

    from datamodules import MotionDataModule
    from motion_rvq.inference import Tokenizer
    from motion_rvq.protocol import evaluate_motions, read_eval_split
    from motion_rvq.training.module import RVQVAEModule

    skeleton, root, mm = layout_dir
    dim = 251 if skeleton == "kit21" else 263
    dm = MotionDataModule(data_dir=root, feature_dim=dim, min_length=24, batch_size=2, pad_multiple=4)
    dm.setup("fit")
    model = dict(input_dim=dim, output_dim=dim, latent_dim=16, hidden_dim=32, num_embeddings=16)
    module = RVQVAEModule(model=model, feature_dim=dim, skeleton=skeleton, mean=dm.mean, std=dm.std)
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False
    )
    (val,) = trainer.validate(module, datamodule=dm, verbose=False)

    tokenizer = Tokenizer(
        model=module.model.eval(), mean=module.mean, std=module.std, config={}, ckpt_path=""
    )
    motions = read_eval_split(dm, "val").motions
    result = evaluate_motions(tokenizer, motions, repeats=1)

    crops = [m[: len(m) // 4 * 4] for m in motions]
    recon = [tokenizer.reconstruct(c).numpy() for c in crops]
    expected = {k: mm * v for k, v in reference_errors(recon, crops).items()}
    assert result["num_frames"] == 60 + 44 + 52
    for key, value in expected.items():
        assert result[key] == pytest.approx(value, rel=1e-4), key
        assert val[f"val/{key}"] == pytest.approx(value, rel=1e-4), key
        assert result[f"{key}_ci95"] == 0.0
    # a body ~1.7 m tall, reconstructed by an untrained model: tens to hundreds of mm, never 1000x
    assert 5 < expected["mpjpe_mm"] < 2000
