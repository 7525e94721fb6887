"""`python -m motion_rvq`: build the default model and show what it does with one batch of motion.

A quick check that the installation works: the Motion-S RVQ-VAE at its defaults, one
training step on random motion, then tokens out and motion back in eval mode.
"""

from __future__ import annotations

import time

import torch

from motion_rvq import RVQVAE, compute_rvq_loss


def main() -> None:
    torch.manual_seed(0)
    model = RVQVAE()  # the defaults: 263 -> 256, ratio 4, 6 x 512 codes
    params = sum(p.numel() for p in model.parameters())
    print(
        f"Motion-S RVQ-VAE: {params / 1e6:.2f} M parameters, {model.num_quantizers} codebooks of "
        f"{model.quantizer.num_embeddings} x {model.quantizer.layers[0].dim}"
    )
    motion = torch.randn(8, 263, 64)
    mask = torch.ones(8, 64, dtype=torch.bool)
    mask[4:, 50:] = False  # four shorter motions, padded
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, betas=(0.9, 0.99))
    model.train()
    start = time.perf_counter()
    recon, tokens, commit = model(motion, mask)
    loss, parts = compute_rvq_loss(recon, motion, commit, mask)
    loss.backward()
    opt.step()
    took = time.perf_counter() - start
    print(
        "one training step (batch 8 x 64 frames): "
        + ", ".join(f"{k} {float(v):.4f}" for k, v in parts.items())
        + f"; {len(tokens)} active layers; {took * 1e3:.0f} ms"
    )
    model.eval()
    tokens = model.encode_to_tokens(motion, mask)
    print(
        f"tokens: {len(tokens)} layers x {tuple(tokens[0].shape)}; padded steps -1: "
        f"{int((tokens[0] == -1).sum())}"
    )
    back = model.decode_from_tokens(tokens)
    print(
        f"decoded from tokens: {tuple(back.shape)}; from the first layer only: "
        f"{tuple(model.decode_from_tokens(tokens[:1]).shape)}"
    )


if __name__ == "__main__":
    main()
