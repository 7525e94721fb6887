"""motion-rvq-eval and motion-rvq-tokenize on a real tiny checkpoint: the last.ckpt of the session's
smoke run (tests/shared_runs.py), evaluated and tokenized once in subprocesses."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def trained(commands, smoke_run, data_cache) -> dict[str, Path]:
    ckpt = smoke_run[1] / "checkpoints" / "last.ckpt"
    evaluated, tokens = commands.together(  # at once, each from its own empty directory
        ("motion-rvq-eval", "data=synthetic", f"ckpt_path={ckpt}", "repeats=3"),
        ("motion-rvq-tokenize", "data=synthetic", f"ckpt_path={ckpt}", "out_dir=tokens"),
    )
    return {"data": data_cache, "ckpt": ckpt, "eval": evaluated.run_dir, "tokens": tokens.cwd / "tokens"}


def test_eval_json_has_the_contract_keys_and_sane_values(trained):
    result = json.loads((trained["eval"] / "eval.json").read_text())
    for key in ("mpjpe_mm", "mpjpe_mm_ci95", "mpjpe_mm_by_depth", "perplexity", "usage", "bits_per_second",
                "feature_mae", "num_motions", "num_frames", "split", "ckpt_path", "note"):  # fmt: skip
        assert key in result, key
    assert result["mpjpe_mm"] > 0 and math.isfinite(result["mpjpe_mm"])
    assert len(result["mpjpe_mm_by_depth"]) == 6 and result["mpjpe_mm_by_depth"][-1] == pytest.approx(
        result["mpjpe_mm"]
    )
    assert len(result["usage"]) == len(result["perplexity"]) == 6
    assert all(0 < u <= 1 for u in result["usage"]) and all(1 <= p <= 32 for p in result["perplexity"])
    assert result["bits_per_second"] == pytest.approx(6 * 5 * 20 / 4)  # 6 layers x log2(32) bits x 5 steps/s
    assert set(result["feature_mae"]) == {"root", "ric", "rot6d", "velocity", "contacts"}
    assert result["split"] == "test" and result["num_motions"] > 0 and result["num_frames"] % 4 == 0
    # crop=first: repeats only reshuffle batches, so the interval is 0 up to rounding
    assert len(result["mpjpe_mm_repeats"]) == 3 and result["mpjpe_mm_ci95"] < 1e-6
    assert str(trained["ckpt"]) == result["ckpt_path"]
    ckpt = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)
    assert result["step"] == ckpt["global_step"] > 0, "which training step was evaluated"


def test_eval_json_has_pa_mpjpe_and_the_acceleration_error_beside_mpjpe(trained):
    result = json.loads((trained["eval"] / "eval.json").read_text())
    for key in ("pa_mpjpe_mm", "pa_mpjpe_frame_mm", "accel_error_mm"):
        assert math.isfinite(result[key]) and result[key] > 0, key
        assert result[f"{key}_ci95"] < 1e-6, key  # crop=first: only the batches reshuffle


@pytest.mark.filterwarnings("ignore:.*isinstance.treespec")
def test_eval_mpjpe_equals_the_modules_validation_mpjpe(trained, compose, tmp_path):
    import lightning as L
    from hydra.utils import instantiate

    from motion_rvq.cli.eval import run_eval
    from motion_rvq.training.module import RVQVAEModule

    ours = run_eval(compose("eval", "data=synthetic", f"ckpt_path={trained['ckpt']}", "split=val",
                            "repeats=1"), tmp_path)  # fmt: skip
    ckpt = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)
    module = RVQVAEModule(**ckpt["hyper_parameters"])
    module.load_state_dict(ckpt["state_dict"])
    dm = instantiate(compose("eval", "data=synthetic", "data.pad_multiple=4").data, _convert_="all")
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False
    )
    (theirs,) = trainer.validate(module, datamodule=dm, verbose=False)
    assert ours["mpjpe_mm"] == pytest.approx(theirs["val/mpjpe_mm"], rel=1e-4)
    for k in range(1, 7):
        assert ours["mpjpe_mm_by_depth"][k - 1] == pytest.approx(theirs[f"val/mpjpe_mm_depth{k}"], rel=1e-4)


def test_eval_normalises_with_the_checkpoints_statistics_not_the_datas(
    trained, compose, monkeypatch, tmp_path
):
    from motion_rvq.cli.eval import run_eval

    data = tmp_path / "data"
    shutil.copytree(trained["data"] / "synthetic", data / "synthetic")
    stats = data / "synthetic"
    np.save(stats / "Mean.npy", np.load(stats / "Mean.npy") + 0.5)
    np.save(stats / "Std.npy", np.load(stats / "Std.npy") * 3.0)
    monkeypatch.setenv("MOTION_RVQ_DATA_DIR", str(data))
    result = run_eval(
        compose("eval", "data=synthetic", f"ckpt_path={trained['ckpt']}", "repeats=1"), tmp_path
    )
    before = json.loads((trained["eval"] / "eval.json").read_text())
    assert result["data_dir"] == str(stats)
    assert result["mpjpe_mm"] == pytest.approx(before["mpjpe_mm"], rel=1e-9)
    assert result["feature_mae"] == pytest.approx(before["feature_mae"], rel=1e-9)


def test_tokens_are_int16_of_the_right_shape_and_decode_to_the_reconstruction(trained):
    from datamodules.dataset import read_split
    from motion_rvq.inference import load_tokenizer, load_tokens, tokens_to_features, tokens_to_joints

    tok = load_tokenizer(trained["ckpt"])
    data = trained["data"] / "synthetic"
    names = read_split(data, "test")
    index = json.loads((trained["tokens"] / "index.json").read_text())
    assert index["names"] == names
    for name, length, n in zip(index["names"], index["lengths"], index["token_lengths"], strict=True):
        raw = np.load(data / "new_joint_vecs" / f"{name}.npy")
        tokens = load_tokens(trained["tokens"] / f"{name}.npy")
        assert tokens.dtype == np.int16 and tokens.shape == (6, math.ceil(len(raw) / 4)) == (6, n)
        assert length == len(raw) and tokens.min() >= 0 and tokens.max() < 32
        assert np.array_equal(tokens, tok.encode(raw).numpy())
        decoded = tokens_to_features(tok, tokens, length=len(raw))
        np.testing.assert_allclose(decoded, tok.reconstruct(raw).numpy(), atol=1e-4)
        assert tokens_to_joints(tok, tokens, length=len(raw)).shape == (len(raw), 22, 3)
        assert tok.decode(tokens[:2]).shape == (4 * n, 263)  # a prefix of the layers decodes too


def test_index_json_is_complete(trained):
    index = json.loads((trained["tokens"] / "index.json").read_text())
    ckpt = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)
    assert index["ckpt_path"] == str(trained["ckpt"]) and index["config"] == ckpt["hyper_parameters"]
    assert index["step"] == ckpt["global_step"] > 0
    assert (index["num_quantizers"], index["num_embeddings"], index["downsampling_ratio"]) == (6, 32, 4)
    assert index["fps"] == 20.0 and index["split"] == "test" and set(index["splits"]) == {"test"}
    assert len(index["names"]) == len(index["lengths"]) == len(index["token_lengths"]) > 0


def test_tokenizer_uses_the_checkpoint_statistics(trained):
    from motion_rvq.inference import load_tokenizer

    tok = load_tokenizer(trained["ckpt"])
    state = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)["state_dict"]
    x = np.random.default_rng(0).normal(size=(10, 263)).astype(np.float32)
    out = tok.normalize(x)
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, (x - state["mean"].numpy()) / state["std"].numpy(), rtol=1e-6)
    np.testing.assert_allclose(tok.denormalize(out), x, rtol=1e-5, atol=1e-5)
    assert not tok.model.training


def test_a_state_dict_that_does_not_fit_the_config_lists_the_keys(trained, tmp_path):
    from motion_rvq.inference import load_tokenizer
    from motion_rvq.training.checkpoints import CheckpointError

    ckpt = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["model"]["num_embeddings"] = 64
    bad = tmp_path / "other.ckpt"
    torch.save(ckpt, bad)
    with pytest.raises(CheckpointError, match=r"other\.ckpt.*quantizer\.layers\.0\..*\(32, 32\).*\(64, 32\)"):
        load_tokenizer(bad)


@pytest.fixture(scope="module")
def refused(trained, commands, tmp_path_factory) -> dict:
    """motion-rvq-eval of a checkpoint that does not exist and motion-rvq-tokenize of a truncated
    one, run at once (each from its own empty directory)."""
    root = tmp_path_factory.mktemp("refused")
    missing, truncated, out_dir = root / "nowhere.ckpt", root / "truncated.ckpt", root / "o"
    truncated.write_bytes(trained["ckpt"].read_bytes()[:1000])
    eval_missing, tokenize_truncated = commands.together(
        ("motion-rvq-eval", "data=synthetic", f"ckpt_path={missing}"),
        ("motion-rvq-tokenize", "data=synthetic", f"ckpt_path={truncated}", f"out_dir={out_dir}"),
        check=False,
    )
    return {"missing": missing, "eval": eval_missing, "truncated": truncated, "tokenize": tokenize_truncated,
            "out_dir": out_dir}  # fmt: skip


def test_missing_ckpt_path_and_an_unknown_protocol_are_clear_errors(refused, trained, compose, tmp_path):
    from motion_rvq.cli.eval import run_eval
    from motion_rvq.protocol import EvalConfigError

    with pytest.raises(EvalConfigError, match="ckpt_path is required"):
        run_eval(compose("eval", "data=synthetic"), tmp_path)
    with pytest.raises(EvalConfigError, match=r"^eval.protocol='foo': expected auto or one of mpjpe, momask"):
        run_eval(
            compose("eval", f"ckpt_path={trained['ckpt']}", "eval.protocol=foo"), tmp_path
        )  # no evaluator
    missing, proc = refused["missing"], refused["eval"]
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and str(missing) in lines[0] and "does not exist" in lines[0]


def test_a_truncated_checkpoint_gives_one_line_naming_the_file(refused):
    truncated, proc = refused["truncated"], refused["tokenize"]
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and str(truncated) in lines[0] and "cannot be read" in lines[0]
    assert not (refused["out_dir"] / "index.json").exists()


def test_eval_sweeps_its_splits_one_eval_at_a_time_per_directory_and_keeps_a_runs_record(
    trained, smoke_run, commands, tmp_path
):
    """`motion-rvq-eval -m split=val,test` ends with the evals it wrote (it said "0 of 2 jobs
    completed" and exited 1, counting metrics.json); two evals started into one directory at
    (the lock of one held): the other is refused (they overwrote each other's); an eval
    into a training run's directory leaves that run's .hydra/ as it was."""
    from shared_runs import copy_run

    from motion_rvq.runs.lock import RunLock

    ckpt = trained["ckpt"]
    swept = commands("motion-rvq-eval", "-m", f"ckpt_path={ckpt}", "split=val,test", "repeats=1")
    (sweep_dir,) = [p.relative_to(swept.cwd) for p in (swept.cwd / "multirun").glob("*/*")]
    assert f"sweep {sweep_dir}: 2 of 2 evals written\n" in swept.stdout
    assert [json.loads((swept.cwd / sweep_dir / j / "eval.json").read_text())["split"] for j in "01"] == [
        "val",
        "test",
    ]
    same = tmp_path / "eval"
    lock = RunLock(same)  # as another eval into it holds it while it runs
    lock.take()
    try:
        refused = commands(
            "motion-rvq-eval", f"ckpt_path={ckpt}", "repeats=1", f"hydra.run.dir={same}", check=False
        )
    finally:
        lock.release()
    assert refused.returncode == 1 and f"{same} is in use by another run" in refused.stderr
    assert not (same / "eval.json").exists()
    run = copy_run(smoke_run[1], tmp_path / "run")
    before = {p.name: p.read_bytes() for p in (run / ".hydra").glob("*.yaml")}
    commands("motion-rvq-eval", f"ckpt_path={ckpt}", "repeats=1", f"hydra.run.dir={run}")
    assert (run / "eval.json").is_file()
    assert {p.name: p.read_bytes() for p in (run / ".hydra").glob("*.yaml")} == before


def test_eval_needs_neither_the_datas_train_split_nor_its_statistics(trained, commands, tmp_path):
    """A directory with the test split only (no train.txt, no Mean.npy/Std.npy): eval normalises
    with the checkpoint's statistics, so it reads no train split for the data's and writes none
    into the user's directory (it failed: train.txt not found)."""
    source, data = trained["data"] / "synthetic", tmp_path / "test-only"
    (data / "new_joint_vecs").mkdir(parents=True)
    names = (source / "test.txt").read_text().split()
    for name in names:
        shutil.copy(source / "new_joint_vecs" / f"{name}.npy", data / "new_joint_vecs")
    shutil.copy(source / "test.txt", data)
    ran = commands("motion-rvq-eval", f"ckpt_path={trained['ckpt']}", "data=humanml3d", f"data.data_dir={data}",
                   "repeats=1")  # fmt: skip
    result = json.loads((ran.run_dir / "eval.json").read_text())
    assert result["num_motions"] == len(names) and math.isfinite(result["mpjpe_mm"])
    assert sorted(p.name for p in data.iterdir()) == ["new_joint_vecs", "test.txt"]
