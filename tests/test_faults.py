"""Faults and bad input: kills, SIGTERM, bad checkpoints, bad configs, weights_only loads.

The fault-injection suite itself is benchmarks/fault_injection.py, run here in full (slow);
the faster tests check each recovery path on its own.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from shared_runs import SMOKE_EVERY, copy_run

from motion_rvq.cli.common import CONFIG_DIR
from motion_rvq.config.checks import check_overrides, validate_config
from motion_rvq.config.schema import ConfigError
from motion_rvq.training.checkpoints import CheckpointError, load_checkpoint
from motion_rvq.training.resuming import check_compatible, choose_resume_checkpoint, incompatibilities

ROOT = Path(__file__).resolve().parent.parent


def last_line(proc) -> str:
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip() and not ln.startswith("[")]
    return lines[-1] if lines else ""


@pytest.fixture
def composed(compose):
    """composed(*overrides): the train config as the command composes it."""
    return lambda *overrides: compose("train", *overrides, outside_run=True)


@pytest.fixture(scope="module")
def run(smoke_run) -> Path:
    """The session's smoke run (tests/shared_runs.py, read-only): 7 steps with checkpoints every
    SMOKE_EVERY (5): last, previous and best."""
    return smoke_run[1]


# ------------------------------------------------------------------------------- configs
BAD_MODEL = [
    ("model.num_quantizers=0", "expected an integer >= 1"),
    ("model.num_embeddings=1", "expected an integer >= 2"),
    ("model.latent_dim=0", "expected an integer >= 1"),
    ("model.hidden_dim=-1", "expected an integer >= 1"),
    ("model.num_layers=0", "expected an integer >= 1"),
    ("model.downsampling_ratio=6", "power of two"),
    ("model.decay=1.0", "[0.0, 1.0)"),
    ("model.quantization_dropout=1.5", "[0.0, 1.0]"),
    ("model.commitment_cost=-0.1", "[0.0, inf)"),
    ("model.dead_code_threshold=-1", "[0.0, inf)"),
    ("model.input_dim=100", "data.feature_dim"),
    ("model.output_dim=12", "data.feature_dim"),
    ("model.num_quantizers=two", "expected an integer"),
]


@pytest.mark.parametrize(("override", "expected"), BAD_MODEL)
def test_each_model_key_out_of_range_is_named_with_its_value(composed, override, expected):
    key, value = override.split("=")
    with pytest.raises(ConfigError) as err:
        validate_config(composed("data=synthetic", override))
    message = str(err.value)
    assert message.startswith(f"{key}=") and value in message and expected in message, message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("+model.codebook=512", "model.codebook=512: unknown key; model has: input_dim"),
        ("+loss.smooth=1", "loss.smooth=1: unknown key"),
        ("+trainer.gpus=2", "trainer.gpus=2: unknown key"),
        ("+data.foo=1", "data.foo=1: unknown key"),
        ("+lr=3", "lr=3: unknown top-level key"),
        ("optim.lr=0", "optim.lr=0: expected a number in (0.0, inf)"),
        ("optim.betas=[0.9]", "optim.betas=[0.9]"),
        ("optim.schedule=linear", "optim.schedule='linear': expected one of constant, cosine, step"),
        ("loss.vel_weight=-1", "loss.vel_weight=-1"),
        ("trainer.max_steps=abc", "trainer.max_steps='abc': expected an integer >= -1"),
        ("trainer.max_steps=0", "trainer.max_steps=0: expected a step count >= 1"),
        ("trainer.precision=fp8", "trainer.precision='fp8'"),
        ("trainer.precision=bf16-true", "trainer.precision='bf16-true': expected 32-true, bf16-mixed"),
        ("trainer.precision=16-true", "not half weights"),
        ("data.batch_size=0", "data.batch_size=0: expected an integer >= 1"),
        ("data.mode=clips", "data.mode='clips'"),
        ("data.mmap=no", "data.mmap='no': expected true or false"),
        ("data.min_length=300", "data.max_length=196: expected at least data.min_length=300"),
        ("data.drop_longer_than=10", "data.drop_longer_than=10: expected at least data.min_length=40"),
        ("callbacks.progress_bar=fancy", "callbacks.progress_bar='fancy'"),
        ("callbacks.checkpoint.every_n_train_steps=-5", "callbacks.checkpoint.every_n_train_steps=-5"),
        ("resume_fallback=maybe", "resume_fallback='maybe'"),
        ("seed=-1", "seed=-1"),
        ("logger.name=../../tb", "logger.name='../../tb': expected a directory name"),
        ("logger.name=", "logger.name="),
        ("+logger.foo=1", "logger.foo=1: unknown key"),
    ],
)
def test_other_bad_values_and_added_unknown_keys_are_named(composed, override, needle):
    with pytest.raises(ConfigError) as err:
        validate_config(composed("data=synthetic", override))
    assert needle in str(err.value), str(err.value)


@pytest.mark.skipif(importlib.util.find_spec("tvm") is not None, reason="tvm is installed here")
def test_a_compile_backend_whose_library_is_missing_is_refused_before_training(composed):
    """model.compile=tvm was listed, accepted, and failed after the data was read and a step ran."""
    with pytest.raises(ConfigError) as err:
        validate_config(composed("data=synthetic", "model.compile=tvm"))
    assert "model.compile='tvm'" in str(err.value) and "tvm" not in str(err.value).split("backend (")[1]


def test_data_dirs_must_exist_unless_a_builder_may_create_them(composed, tmp_path):
    with pytest.raises(ConfigError, match=r"data.data_dir='/no/such/HumanML3D': no such directory"):
        validate_config(composed("data=humanml3d", "data.data_dir=/no/such/HumanML3D"))
    with pytest.raises(ConfigError, match=r"nor its parent"):
        validate_config(composed("data=synthetic", "data.data_dir=/no/such/place/synthetic"))
    validate_config(composed("data=synthetic", f"data.data_dir={tmp_path / 'new'}"))  # created by the build
    validate_config(
        composed(f"paths.data_dir={tmp_path / 'cache' / 'deep'}")
    )  # the default cache, made on demand
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="expected a directory, found a file"):
        validate_config(composed("data=humanml3d", f"data.data_dir={tmp_path / 'file'}"))


def test_the_shipped_configs_pass(composed):
    for overrides in ([], ["data=synthetic"], ["experiment=momask_humanml3d", f"data.data_dir={ROOT}"],
                      ["debug=smoke"], ["trainer=ddp_cpu"], ["+sweep=codebook_size"]):  # fmt: skip
        validate_config(composed(*overrides))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["model.codebook=512"], "model.codebook=512: unknown key 'codebook' in model; model has: input_dim"),
        (
            ["data=humanml4d"],
            "data=humanml4d is not an option of the data group; options: demo, humanml3d, kit",
        ),
        (["-m", "data=demo,nope"], "data=nope is not an option"),
        (["-m", "model.size=1,2"], "unknown key 'size' in model"),
        (["trainer.gpu=1"], "unknown key 'gpu' in trainer"),
    ],
)
def test_unknown_keys_on_the_command_line_give_one_line(argv, needle):
    problem = check_overrides(CONFIG_DIR, "train", argv)
    assert problem is not None and needle in problem and "\n" not in problem, problem


def test_known_overrides_and_sweeps_pass_the_command_line_check():
    for argv in (["model.num_embeddings=256"], ["-m", "model.num_embeddings=256,512"], ["+sweep=depth", "-m"],
                 ["experiment=momask_kit", "optim.lr=1e-3"], ["hydra.run.dir=x", "+model.new=1"]):  # fmt: skip
        assert check_overrides(CONFIG_DIR, "train", argv) is None, argv


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="a GPU is visible")
def test_a_gpu_asked_for_where_there_is_none_is_named_by_its_key(composed, tmp_path):
    from motion_rvq.training.fit import run_training

    with pytest.raises(
        ConfigError, match=r"^trainer.accelerator='gpu': no CUDA GPU is visible on this machine"
    ):
        run_training(composed("debug=smoke", "trainer=gpu"), tmp_path)


def test_a_bad_config_exits_before_training_with_one_line(commands):
    proc, unknown = commands.together(
        ("motion-rvq-train", "data=synthetic", "model.num_quantizers=0"),
        ("motion-rvq-train", "model.codebook=512"),
        check=False,
    )
    run_dir = proc.run_dir
    assert proc.returncode != 0
    assert (
        last_line(proc)
        == "motion-rvq-train failed: ConfigError: model.num_quantizers=0: expected an integer >= 1"
    )
    assert "Traceback" not in proc.stderr
    assert not (run_dir / "checkpoints").exists() and not (run_dir / "tensorboard").exists()
    assert json.loads((run_dir / "metrics.json").read_text())["status"] == "failed"
    assert unknown.returncode == 2 and "unknown key 'codebook' in model" in last_line(unknown)
    assert len(unknown.stderr.strip().splitlines()) == 1


def test_a_feature_dim_that_does_not_match_the_data_names_the_key(run):
    # the run's synthetic data (263 features) with the KIT-ML dim
    from datamodules import MotionDataModule
    from datamodules.dataset import MotionDataError

    cfg = json.loads(
        json.dumps(dict(__import__("yaml").safe_load((run / "config.yaml").read_text())["data"]))
    )
    cfg.pop("_target_")
    cfg["feature_dim"] = 251
    with pytest.raises(MotionDataError, match=r"^data.feature_dim=251: the motions of .* have 263 features"):
        MotionDataModule(**cfg).setup("fit")


# --------------------------------------------------------------------------- checkpoints
def test_truncated_corrupted_and_pickled_checkpoints_name_the_file(run, tmp_path):
    data = (run / "checkpoints" / "last.ckpt").read_bytes()
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(data[: len(data) // 3])
    corrupted = tmp_path / "corrupted.ckpt"
    noisy = bytearray(data)
    for i in range(100, len(noisy), 997):
        noisy[i] ^= 0x5A
    corrupted.write_bytes(bytes(noisy))
    for path in (truncated, corrupted):
        with pytest.raises(CheckpointError, match=re.escape(str(path))):
            load_checkpoint(path)
    pickled = tmp_path / "pickled.ckpt"
    checkpoint = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    checkpoint["hyper_parameters"]["namespace"] = argparse.Namespace(lr=1.0)
    torch.save(checkpoint, pickled)
    with pytest.raises(CheckpointError, match="needs pickle to load"):
        load_checkpoint(pickled)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.ckpt")


def test_a_checkpoint_of_another_config_names_the_mismatching_keys(run):
    from motion_rvq.training.module import RVQVAEModule

    checkpoint = load_checkpoint(run / "checkpoints" / "last.ckpt")
    model = dict(checkpoint["hyper_parameters"]["model"], num_embeddings=64)
    other = RVQVAEModule(model=model, feature_dim=263)
    problems = incompatibilities(checkpoint, other)
    assert problems[0] == "model.num_embeddings: checkpoint 32, config 64"
    assert any(
        "model.quantizer.layers.0.codebook: checkpoint (32, 32), model (64, 32)" in p for p in problems
    )
    with pytest.raises(
        CheckpointError, match=r"last.ckpt was written for another configuration: model.num_embeddings"
    ):
        check_compatible(run / "checkpoints" / "last.ckpt", checkpoint, other)
    saved = checkpoint["state_dict"]
    same = RVQVAEModule(
        model=checkpoint["hyper_parameters"]["model"], feature_dim=263, mean=saved["mean"], std=saved["std"]
    )
    assert incompatibilities(checkpoint, same) == []
    other_data = RVQVAEModule(model=checkpoint["hyper_parameters"]["model"], feature_dim=263)
    (problem,) = incompatibilities(checkpoint, other_data)  # the same model, other data statistics
    assert problem.startswith("the training data's statistics (Mean.npy, Std.npy in data.data_dir)")


def test_resume_falls_back_to_the_newest_good_checkpoint_only_when_asked(run, tmp_path):
    import shutil

    ckpts = tmp_path / "checkpoints"
    shutil.copytree(run / "checkpoints", ckpts)
    assert {p.name for p in ckpts.glob("*.ckpt")} >= {"last.ckpt", "previous.ckpt"}
    assert load_checkpoint(ckpts / "previous.ckpt")["global_step"] == SMOKE_EVERY
    assert choose_resume_checkpoint(ckpts) == (ckpts / "last.ckpt", [])
    (ckpts / "last.ckpt").write_bytes((ckpts / "last.ckpt").read_bytes()[:500])
    with pytest.raises(CheckpointError, match=r"last.ckpt cannot be read.*resume_fallback=true resumes"):
        choose_resume_checkpoint(ckpts)
    path, rejected = choose_resume_checkpoint(ckpts, fallback=True)
    assert len(rejected) == 1 and "last.ckpt" in rejected[0]
    assert load_checkpoint(path)["global_step"] == max(
        load_checkpoint(p)["global_step"] for p in ckpts.glob("*.ckpt") if p.name != "last.ckpt"
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert choose_resume_checkpoint(empty) == (None, [])


def test_resume_with_a_corrupted_last_checkpoint_and_fallback(run, commands, tmp_path):
    copy = copy_run(run, tmp_path / "run")
    last = copy / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[:1000])
    proc = commands("motion-rvq-train", f"resume={copy}", "trainer.max_steps=12", check=False)
    assert proc.returncode == 1
    assert "last.ckpt cannot be read" in last_line(proc) and "resume_fallback=true" in last_line(proc)
    proc = commands("motion-rvq-train", f"resume={copy}", "trainer.max_steps=12", "resume_fallback=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "resume_fallback: resuming from" in proc.stdout + proc.stderr
    assert load_checkpoint(last)["global_step"] == 12
    assert (copy / "checkpoints" / "last.ckpt.bad").is_file()  # kept for inspection, never a candidate
    # TensorBoard: the steps past the resumed one that the first session logged are purged
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

    tb = EventMultiplexer().AddRunsFromDirectory(str(copy / "tensorboard"))
    tb.Reload()
    steps = [e.step for run in tb.Runs() for e in tb.Scalars(run, "train/loss")] if tb.Runs() else []
    assert sorted(steps) == list(range(12)), steps


# --------------------------------------------------------------------------- weights_only
# the one load that may unpickle: the user's T2M evaluator behind evaluator.trust_checkpoint=true
OPTED_IN = {("files.py", "torch.load(path, map_location=device, weights_only=False)")}


def test_every_checkpoint_load_uses_weights_only():
    loads = []
    for path in [
        *ROOT.glob("motion_rvq/**/*.py"),
        *ROOT.glob("datamodules/*.py"),
        *ROOT.glob("benchmarks/*.py"),
    ]:
        text = path.read_text()
        for match in re.finditer(r"torch\.load\(", text):
            call = text[match.start() : text.find(")", match.end()) + 1]
            loads.append((path.name, call))
            if (path.name, call) in OPTED_IN:
                continue
            assert "weights_only=True" in call, f"{path}: {call}"
        for match in re.finditer(r"\.(fit|validate|test)\([^)]*ckpt_path", text):
            call = text[match.start() : text.find(")", match.end()) + 1]
            assert "weights_only=True" in call, f"{path}: {call}"
    assert len(loads) >= 3


# --------------------------------------------------------------------------- kills
@pytest.mark.slow
def test_fault_injection_suite(tmp_path):
    """3 SIGKILLs of one real run (one during a step, one during a validation, one between a
    checkpoint's write and its rename), resumed after each, and a SIGTERM and 60 malformed motion
    files: a shorter draw of benchmarks/fault_injection.py, whose full draw the README reports
    (the bad configs and checkpoints are the tests above)."""
    out = tmp_path / "faults.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "fault_injection.py"), "--kills", "3", "--kills-per-run", "3",
         "--npy", "60", "--bad-configs", "0", "--no-checkpoints", "--json", str(out)],
        capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert out.is_file(), proc.stdout[-3000:] + proc.stderr[-3000:]
    figures = json.loads(out.read_text())
    assert figures["sigkills"] == 3 and figures["runs_recovered_bitwise"] == figures["runs"], proc.stdout
    assert figures["most_steps_lost"] <= figures["checkpoint_interval"]
    assert figures["partial_files_seen"] == 0
    assert figures["sigterm"]["ok"] and figures["sigterm"]["resumed_bitwise"], figures["sigterm"]
    assert figures["crashes_without_clear_message"] == 0, figures["unclear"]
    assert proc.returncode == 0, proc.stdout[-3000:]


@pytest.mark.parametrize(("config", "argv", "needle"), [
    ("eval", ["ckpt_path=x", "splt=test"], "unknown key 'splt' in the config; the config has: data, evaluator, paths, ckpt_path"),
    ("tokenize", ["data=kitt"], "data=kitt is not an option of the data group"),
    ("eval", ["ckpt_path=x", "split=test", "data=synthetic"], None),
])  # fmt: skip
def test_eval_and_tokenize_check_their_command_lines_too(config, argv, needle):
    problem = check_overrides(CONFIG_DIR, config, argv)
    assert problem == needle if needle is None else needle in problem
