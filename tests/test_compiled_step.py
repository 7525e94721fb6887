"""The training step without host synchronisation: one graph under torch.compile(fullgraph=True),
the same numbers compiled and eager, and no value read back from the device inside it."""

from __future__ import annotations

import copy
import shutil
import traceback

import lightning as L
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from motion_rvq.model import rowconv
from motion_rvq.training.module import RVQVAEModule

TINY = dict(
    input_dim=263,
    output_dim=263,
    latent_dim=32,
    hidden_dim=32,
    num_quantizers=4,
    num_embeddings=16,
    quantization_dropout=0.5,
    dead_code_threshold=2.0,  # codes die and restart within three steps
)
# the aten ops behind a host read: .item() / bool() / int() / float() of a tensor, and the ops
# whose output shape depends on the data (boolean indexing, nonzero, masked_select, unique); and
# a tensor made from host data (torch.tensor(x, device=...)): on a GPU a copy from the host that waits
HOST_READS = {
    "_local_scalar_dense",
    "lift_fresh",
    "nonzero",
    "masked_select",
    "_unique2",
    "unique_consecutive",
    "unique_dim",
}


class NoHostReads(TorchDispatchMode):
    """Raises at any op that reads a device value back to the host (also in the backward)."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.overloadpacket.__name__ in HOST_READS:
            raise AssertionError(f"host read inside the step: {func}")
        return func(*args, **(kwargs or {}))


def batch(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    motion = torch.randn(4, 263, 32, generator=g)
    mask = torch.ones(4, 32, dtype=torch.bool)
    mask[1, 21:] = False
    mask[3, 9:] = False
    return motion * mask.unsqueeze(1), mask


def initialised_module() -> RVQVAEModule:
    """A module in training mode whose codebooks the first batch initialised (eagerly)."""
    torch.manual_seed(0)
    module = RVQVAEModule(model=TINY, feature_dim=263)
    module.train()
    module._model_step(*batch(0), num_active=4)
    assert module.model.quantizer.ready
    return module


def codebook_buffers(module: RVQVAEModule) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.model.quantizer.state_dict().items()}


def test_the_training_step_is_one_graph_without_a_break():
    module = initialised_module()
    motion, mask = batch(1)

    def step(motion, mask):
        _, total, parts, counts, restarted, _ = module._model_step(motion, mask, 3)
        return total, parts, counts, restarted

    explained = torch._dynamo.explain(step)(motion, mask)
    assert explained.graph_break_count == 0, [b.reason for b in explained.break_reasons]
    assert explained.graph_count == 1
    module.model.eval()
    explained = torch._dynamo.explain(module.model.encode_to_tokens)(motion, mask)
    assert explained.graph_break_count == 0, [b.reason for b in explained.break_reasons]


def test_compiled_and_eager_steps_give_the_same_outputs_gradients_and_codebooks():
    # Compiled, the networks run torch's convolution modules; eager, on the CPU, the row layout,
    # which tests/test_fastconv.py holds to them. Here eager takes the modules too.
    with rowconv.disabled():
        compiled_and_eager_steps_agree("aot_eager", depths=(4, 2, 3))


@pytest.mark.skipif(
    not any(shutil.which(c) for c in ("g++", "c++", "clang++")), reason="inductor needs a C++ compiler"
)
def test_the_step_inductor_compiles_gives_eagers_codebooks_and_restarts():
    # model.compile=true as users set it, through the module's own torch.compile call: inductor's
    # scatter for the EMA sums and its own random numbers each made the codebooks drift from eager
    with rowconv.disabled():
        compiled_and_eager_steps_agree("inductor", depths=(4, 4, 3), encode=False)


def compiled_and_eager_steps_agree(backend: str, depths: tuple[int, ...], encode: bool = True) -> None:
    torch._dynamo.reset()
    eager = initialised_module()
    compiled = copy.deepcopy(eager)
    compiled.compile_backend = backend
    compiled.configure_model()
    compiled_step = compiled._compiled_step
    restarted_total = 0
    for step, depth in enumerate(depths, start=1):
        motion, mask = batch(step)
        results = []
        for module, fn in ((eager, eager._model_step), (compiled, compiled_step)):
            module.zero_grad()
            torch.manual_seed(100 + step)  # the restarts' draw
            recon, total, _, counts, restarted, active = fn(motion, mask, depth)
            total.backward()
            grads = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
            results.append((recon, total, counts, restarted, active, grads, codebook_buffers(module)))
        (r0, t0, c0, s0, a0, g0, b0), (r1, t1, c1, s1, a1, g1, b1) = results
        assert a0 == a1 == depth
        torch.testing.assert_close(r1, r0, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(t1, t0, rtol=1e-5, atol=1e-5)
        assert all(torch.equal(x, y) for x, y in zip(c0, c1, strict=True))
        assert all(torch.equal(x, y) for x, y in zip(s0, s1, strict=True))
        restarted_total += sum(int(x) for x in s0)
        assert g0.keys() == g1.keys() and len(g0) > 0
        for name in g0:
            torch.testing.assert_close(g1[name], g0[name], rtol=1e-5, atol=1e-5, msg=name)
        for name in b0:
            torch.testing.assert_close(b1[name].float(), b0[name].float(), rtol=1e-5, atol=1e-5, msg=name)
    assert restarted_total > 0, "restarts should be in play"
    if not encode:
        return
    motion, mask = batch(9)
    eager.model.eval()
    compiled.model.eval()
    encode = torch.compile(compiled.model.encode_to_tokens, backend="aot_eager", fullgraph=True)
    for a, b in zip(eager.model.encode_to_tokens(motion, mask), encode(motion, mask), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("mask_kind", ["padded", "all real", "none"])
def test_no_value_is_read_back_to_the_host_in_the_step(mask_kind):
    module = initialised_module()
    motion, mask = batch(2)
    if mask_kind == "all real":
        mask = torch.ones_like(mask)
    elif mask_kind == "none":  # an unpadded batch, as the host found it
        mask = None
    depth = module.model.quantizer.draw_num_active()  # the host's decision, before the step
    with NoHostReads():
        _, total, _, _, _, _ = module._model_step(motion, mask, depth)
        total.backward()
        module.model.eval()
        module.model.encode_to_tokens(motion, mask)
    with pytest.raises(AssertionError, match="host read"), NoHostReads():
        bool(total > 0)  # the guard itself works


class DeviceReads(TorchDispatchMode):
    """Records the Python call sites of every value read back to the host while `on` (the ops
    of HOST_READS but a tensor made from host data, which the loop does on purpose for host values)."""

    def __init__(self) -> None:
        super().__init__()
        self.on = False
        self.sites: list[list[str]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if self.on and name in HOST_READS and name != "lift_fresh":
            self.sites.append([f"{f.name} ({f.filename}:{f.lineno})" for f in traceback.extract_stack()])
        return func(*args, **(kwargs or {}))


class ReadWindow(L.Callback):
    """Opens `reads` over every training step after the first (the codebooks' initialisation,
    a host decision), with what Lightning does between the steps of an epoch, and over every
    validation step; closed between them (a DataLoader draws its epoch's seed on the host)."""

    reads: DeviceReads | None = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.reads.on = trainer.global_step >= 1

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step >= trainer.max_steps:  # the last: the final validation sets up next
            self.reads.on = False

    def on_train_epoch_end(self, trainer, pl_module):
        self.reads.on = False

    def on_validation_start(self, trainer, pl_module):
        self.reads.on = False

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        self.reads.on = True

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
        self.reads.on = False

    def on_train_end(self, trainer, pl_module):
        self.reads.on = False


def test_a_real_fit_reads_no_value_back_in_its_training_and_validation_steps(fit_with_callback):
    """Lightning's loop around the step too, through the real run_training: no training step
    reads a device value back between the scalars' reads (every log_every_n_steps, one
    .tolist()). Neither a progress-bar value (Lightning reads those back at every step, so none
    is logged) nor the non-finite-loss check (the fused AdamW skips a flagged update on the
    device). The one read left is the dropout depth's draw from torch's CPU generator, a host
    tensor also when training on a GPU. Nor does a validation step (the rate-distortion curve
    decodes its own tokens unchecked)."""
    ReadWindow.reads = reads = DeviceReads()
    with reads:
        metrics = fit_with_callback(f"{__name__}.ReadWindow", "trainer.max_steps=12")
    assert metrics["status"] == "completed"
    elsewhere = [s for s in reads.sites if not any(site.startswith("draw_num_active ") for site in s)]
    assert not elsewhere, "a device value read back in a training or validation step, at:\n" + "\n".join(
        elsewhere[0][-12:]
    )
    assert reads.sites, "the dropout draw's host reads should be seen: the window is open"


def test_a_compiled_module_trains_at_every_dropout_depth_padded_or_not_then_validates():
    """model.compile=true under quantization dropout: a graph per depth (padded and unpadded
    batches share it) and one for validation, more than dynamo's default limit of 8 graphs,
    which under fullgraph=True would be a hard error at the ninth."""
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    depth = 8
    module = RVQVAEModule(model={**TINY, "num_quantizers": depth, "compile": "eager"}, feature_dim=263)
    module.configure_model()
    module.train()
    motion, mask = batch(0)
    padded = {"motion": motion.transpose(1, 2), "mask": mask, "padded": True}
    full = {"motion": motion.transpose(1, 2), "mask": torch.ones_like(mask), "padded": False}
    module._forward(padded)  # eager: the codebooks' initialisation
    assert module._step_function() is module._compiled_step
    for k in range(1, depth + 1):
        module.model.quantizer.draw_num_active = lambda k=k: k
        for b in (padded, full):
            _, _, active, total, _, used_mask = module._forward(b)
            total.backward()
            assert active == k and used_mask is not None
    module.eval()
    with torch.no_grad():
        module._forward(full)
    assert counters["stats"]["unique_graphs"] == depth + 1


def test_an_unpadded_batch_takes_the_unmasked_path_eagerly_and_the_masked_one_compiled():
    """The check compared the step with `self._model_step`, a new bound method at each access:
    every eager batch took the masked path (the same numbers, the slower path)."""
    from datamodules.resident import PADDED

    module = initialised_module()
    motion = torch.randn(4, 32, 263)
    unpadded = {"motion": motion, "mask": torch.ones(4, 32, dtype=torch.bool), PADDED: False}
    assert module._forward(unpadded)[-1] is None
    padded = {**unpadded, PADDED: True}
    assert torch.equal(module._forward(padded)[-1], padded["mask"])
    module.compile_backend = "aot_eager"
    module.configure_model()
    assert torch.equal(module._forward(unpadded)[-1], unpadded["mask"]), "compiled: one graph per depth"
