"""bf16-mixed training with the quantizer in float32, and torch.compile of encoder and decoder
that leaves checkpoints unchanged. Real Lightning fits on the CPU (CPU autocast has bfloat16)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch

from datamodules import MotionDataModule
from motion_rvq.training.module import RVQVAEModule

TINY_MODEL = dict(input_dim=263, output_dim=263, latent_dim=32, hidden_dim=64, num_embeddings=32)

pytestmark = pytest.mark.filterwarnings("ignore:.*isinstance.treespec")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data") / "synthetic"


def datamodule(data_dir: Path) -> MotionDataModule:
    dm = MotionDataModule(data_dir=data_dir, builder="synthetic", batch_size=8, feature_dim=263)
    dm.prepare_data()
    dm.setup("fit")
    return dm


class Losses(L.Callback):
    """Every training loss, and the dtypes met inside the model."""

    def __init__(self) -> None:
        self.losses: list[float] = []
        self.dtypes: dict[str, set[torch.dtype]] = {
            "conv": set(),
            "quantizer_in": set(),
            "quantizer_out": set(),
        }

    def on_fit_start(self, trainer, pl_module) -> None:
        conv = pl_module.model.encoder.blocks[0].conv
        conv.register_forward_hook(lambda m, i, o: self.dtypes["conv"].add(o.dtype))
        quantizer = pl_module.model.quantizer

        def record(module, inputs, output):
            self.dtypes["quantizer_in"].add(inputs[0].dtype)
            self.dtypes["quantizer_out"].add(output[0].dtype)

        quantizer.register_forward_hook(record)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


def fit(data_dir: Path, steps: int, module: RVQVAEModule | None = None, **trainer_kwargs):
    dm = datamodule(data_dir)
    torch.manual_seed(0)
    module = module or RVQVAEModule(model=TINY_MODEL, feature_dim=263, mean=dm.mean, std=dm.std)
    losses = Losses()
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=steps,
        limit_val_batches=2,
        val_check_interval=steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[losses],
        **trainer_kwargs,
    )
    trainer.fit(module, datamodule=dm)
    return trainer, module, losses


def test_a_bf16_mixed_fit_keeps_the_quantizer_float32_and_the_losses_finite(data_dir):
    trainer, module, seen = fit(data_dir, 4, precision="bf16-mixed")
    assert trainer.global_step == 4
    assert seen.dtypes["conv"] == {torch.bfloat16}  # autocast was on: the test tests bf16
    assert seen.dtypes["quantizer_out"] == {torch.float32}
    assert len(seen.losses) == 4 and all(torch.isfinite(torch.tensor(seen.losses)))
    for layer in module.model.quantizer.layers:
        for buf in (layer.codebook, layer.cluster_size, layer.embed_sum):
            assert buf.dtype == torch.float32 and torch.isfinite(buf).all()
        assert bool(layer.initialized)
    for name, p in module.named_parameters():
        assert p.dtype == torch.float32, name  # mixed precision keeps float32 weights
    norm = module.model.encoder.blocks[1].norm
    assert norm.running_var.dtype == torch.float32 and torch.isfinite(norm.running_var).all()
    metrics = trainer.callback_metrics
    for key in ("val/mpjpe_mm", "val/loss", "val/commit", "val/perplexity_q0"):
        assert torch.isfinite(metrics[key]), key


def test_trainer_gpu_accepts_bf16_mixed_and_32_true(compose, tiny_training):
    from omegaconf import OmegaConf

    for precision in ("bf16-mixed", "32-true"):
        cfg = compose("train", "trainer=gpu", f"trainer.precision={precision}", *tiny_training)
        kwargs = OmegaConf.to_container(cfg.trainer, resolve=True)
        assert kwargs["precision"] == precision and kwargs["accelerator"] == "gpu"
        kwargs["accelerator"] = "cpu"  # no GPU here: the rest of trainer=gpu builds a Trainer as it is
        trainer = L.Trainer(**kwargs, logger=False, enable_checkpointing=False)
        assert str(trainer.precision) == precision


# --------------------------------------------------------------------------- torch.compile
def test_a_compiled_step_keeps_keys_and_checkpoints_load_either_way(data_dir, tmp_path):
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    trainer, compiled, _ = fit(
        data_dir,
        2,
        module=RVQVAEModule(model={**TINY_MODEL, "compile": "eager"}, feature_dim=263),
    )
    assert compiled.compile_backend == "eager"
    assert compiled._compiled_step is not None  # configure_model compiled the step
    assert compiled.model.encoder._compiled_call_impl is None  # no module wrapped
    assert counters["stats"]["unique_graphs"] >= 1  # the fit really ran the step through torch.compile
    plain = RVQVAEModule(model=TINY_MODEL, feature_dim=263)
    assert list(compiled.state_dict()) == list(plain.state_dict())  # no _orig_mod. anywhere
    assert compiled.hparams["model"] == plain.hparams["model"]  # no `compile` in the saved config
    assert "compile" not in compiled.hparams

    path = tmp_path / "compiled.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    assert list(ckpt["state_dict"]) == list(plain.state_dict())
    plain.load_state_dict(ckpt["state_dict"])  # compiled -> plain, strict
    again = RVQVAEModule(model={**TINY_MODEL, "compile": "eager"}, feature_dim=263)
    again.configure_model()
    again.load_state_dict(plain.state_dict())  # plain -> compiled, strict
    x = torch.randn(2, 263, 16)
    plain.model.eval()
    again.model.eval()
    with torch.no_grad():
        assert torch.allclose(plain.model(x)[0], again.model(x)[0], atol=1e-5)
    assert list(again.state_dict()) == list(plain.state_dict())


@pytest.mark.parametrize("value", ["fast", 1, "yes"])
def test_a_bad_compile_value_names_the_key(value):
    with pytest.raises(ValueError, match=r"model\.compile=") as info:
        RVQVAEModule(model={**TINY_MODEL, "compile": value}, feature_dim=263)
    assert "inductor" in str(info.value)


def test_compile_false_compiles_nothing():
    module = RVQVAEModule(model={**TINY_MODEL, "compile": False}, feature_dim=263)
    module.configure_model()
    assert module.compile_backend is None
    assert module._compiled_step is None


# --------------------------------------------------------------------------- the data's statistics
def test_a_module_given_no_statistics_takes_the_datamodules_and_a_checkpoint_keeps_them(data_dir, tmp_path):
    """Without mean/std the module trained with mean 0 / std 1: val/mpjpe_mm was read from the
    wrong joints and the checkpoint's tokenizer normalised with them, silently."""
    dm = datamodule(data_dir)
    torch.manual_seed(1)
    given_trainer, _, _ = fit(data_dir, 2, module=RVQVAEModule(model=TINY_MODEL, mean=dm.mean, std=dm.std))
    torch.manual_seed(1)
    trainer, module, _ = fit(data_dir, 2, module=RVQVAEModule(model=TINY_MODEL))
    torch.testing.assert_close(module.mean, dm.mean, rtol=0, atol=0)
    torch.testing.assert_close(module.std, dm.std, rtol=0, atol=0)
    assert trainer.callback_metrics["val/mpjpe_mm"] == given_trainer.callback_metrics["val/mpjpe_mm"]
    path = tmp_path / "taken.ckpt"
    trainer.save_checkpoint(path)
    loaded = RVQVAEModule.load_from_checkpoint(path, weights_only=True)
    torch.testing.assert_close(loaded.mean, dm.mean, rtol=0, atol=0)
    assert loaded._has_statistics, "a checkpoint's statistics are never replaced by a datamodule's"


@pytest.mark.parametrize(
    ("stats", "words"),
    [
        (dict(mean=torch.zeros(251), std=torch.ones(251)), ["mean has shape (251,)", "(263,)"]),
        (dict(mean=torch.zeros(263), std=torch.zeros(263)), ["std", "> 0"]),
        (dict(mean=torch.full((263,), float("nan")), std=torch.ones(263)), ["mean", "finite"]),
        (dict(mean=torch.zeros(263)), ["no std", "both"]),
    ],
)
def test_bad_statistics_are_refused_when_the_module_is_made(stats, words):
    with pytest.raises(ValueError) as info:
        RVQVAEModule(model=TINY_MODEL, feature_dim=263, **stats)
    assert all(w in str(info.value) for w in words), str(info.value)
