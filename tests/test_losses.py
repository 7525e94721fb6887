"""compute_rvq_loss: the four terms, their weights, and masks as true means."""

import torch
import torch.nn.functional as F

from motion_rvq import compute_rvq_loss


def test_unmasked_terms_are_the_seed_cards_formulas_with_its_weights():
    recon, target = torch.randn(2, 263, 20), torch.randn(2, 263, 20)
    commit = torch.tensor(0.7)
    total, parts = compute_rvq_loss(recon, target, commit)
    rec = F.smooth_l1_loss(recon, target)
    glob = F.smooth_l1_loss(recon[:, :4], target[:, :4])
    vel = F.smooth_l1_loss(recon[..., 1:] - recon[..., :-1], target[..., 1:] - target[..., :-1])
    torch.testing.assert_close(parts["rec"], rec)
    torch.testing.assert_close(parts["global"], glob)
    torch.testing.assert_close(parts["vel"], vel)
    torch.testing.assert_close(parts["commit"], commit)
    torch.testing.assert_close(total, rec + 1.5 * glob + 2.0 * vel + 0.02 * commit)
    total2, _ = compute_rvq_loss(recon, target, commit, global_weight=0.0, vel_weight=1.0, commit_weight=1.0)
    torch.testing.assert_close(total2, rec + vel + commit)


def test_masked_terms_are_true_means_over_real_frames():
    recon, target = torch.randn(2, 6, 10), torch.randn(2, 6, 10)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 4:] = False
    _, parts = compute_rvq_loss(recon, target, torch.tensor(0.0), mask=mask)
    err = F.smooth_l1_loss(recon, target, reduction="none")
    real = torch.cat([err[0], err[1, :, :4]], dim=1)  # (D, 14 real frames)
    torch.testing.assert_close(parts["rec"], real.mean())
    vr, vt = recon.diff(dim=2), target.diff(dim=2)
    verr = F.smooth_l1_loss(vr, vt, reduction="none")
    pairs = torch.cat([verr[0], verr[1, :, :3]], dim=1)  # only differences between two real frames
    torch.testing.assert_close(parts["vel"], pairs.mean())
    groot = torch.cat([err[0, :4], err[1, :4, :4]], dim=1)
    torch.testing.assert_close(parts["global"], groot.mean())


def test_the_loss_gradient_is_zero_at_padded_frames_and_the_true_means_gradient_elsewhere():
    recon = torch.randn(2, 6, 10, requires_grad=True)
    target = torch.randn(2, 6, 10)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[0, 7:] = False
    total, _ = compute_rvq_loss(recon, target, torch.tensor(0.3), mask=mask)
    total.backward()
    assert float(recon.grad[0, :, 7:].abs().max()) == 0.0
    # the gradient of the same loss written out over the real frames only (7 + 10 frames)
    ref = recon.detach().clone().requires_grad_(True)
    real = [ref[0, :, :7], ref[1]]
    goal = [target[0, :, :7], target[1]]
    rec = torch.cat(
        [F.smooth_l1_loss(r, t, reduction="none") for r, t in zip(real, goal, strict=True)], 1
    ).mean()
    glob = torch.cat(
        [F.smooth_l1_loss(r[:4], t[:4], reduction="none") for r, t in zip(real, goal, strict=True)], 1
    ).mean()
    vel = torch.cat(
        [
            F.smooth_l1_loss(r.diff(dim=1), t.diff(dim=1), reduction="none")
            for r, t in zip(real, goal, strict=True)
        ],
        1,
    ).mean()
    (rec + 1.5 * glob + 2.0 * vel + 0.02 * 0.3).backward()
    torch.testing.assert_close(recon.grad, ref.grad)
    assert float(recon.grad[0, :, :7].abs().max()) > 0


def test_mismatched_shapes_are_rejected():
    import pytest

    with pytest.raises(ValueError, match="recon"):
        compute_rvq_loss(torch.randn(2, 6, 10), torch.randn(2, 6, 9), torch.tensor(0.0))
    with pytest.raises(ValueError, match="mask"):
        compute_rvq_loss(
            torch.randn(2, 6, 10),
            torch.randn(2, 6, 10),
            torch.tensor(0.0),
            mask=torch.ones(2, 9, dtype=torch.bool),
        )
