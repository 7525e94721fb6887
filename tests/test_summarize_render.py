"""motion-rvq-summarize on fake and real sweeps; motion-rvq-render GIFs from features, joints,
tokens and a real checkpoint, and its errors on bad inputs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from shared_runs import copy_run

from datamodules.synthetic import generate_motion
from motion_rvq.cli.render import main as render_main
from motion_rvq.cli.summarize import main as summarize_main
from motion_rvq.features import joints_to_features


def write_job(sweep: Path, num: int, overrides: list[str], metrics: dict | None) -> Path:
    """A job dir as Hydra and the training command leave it."""
    job = sweep / str(num)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if metrics is not None:
        (job / "metrics.json").write_text(json.dumps(metrics))
    return job


def completed_metrics(layers: int, mpjpe: float) -> dict:
    m = {"status": "completed", "step": 100, "val/mpjpe_mm": mpjpe, "val/rec": mpjpe / 100, "val/loss": 1.0}
    for i in range(layers):
        m[f"val/usage_q{i}"] = 0.5
        m[f"val/perplexity_q{i}"] = 10.0 + i
        m[f"val/mpjpe_mm_depth{i + 1}"] = mpjpe * (layers - i)
    return m


@pytest.fixture
def fake_sweep(tmp_path: Path) -> Path:
    """Twelve jobs (to pin numeric, not lexical, order): 2 x 6 grid, job 3 failed, job 11 without
    metrics.json; a non-numeric swept value (optimizer name)."""
    sweep = tmp_path / "sweep"
    num = 0
    for optim in ("adamw", "sgd"):
        for layers in range(1, 7):
            overrides = ["data=synthetic", f"optim={optim}", f"model.num_quantizers={layers}"]
            metrics = completed_metrics(layers, 50.0 + layers + (5 if optim == "sgd" else 0))
            if num == 3:
                metrics = {
                    "status": "failed",
                    "step": 7,
                    "error": "Traceback...\nValueError: num_embeddings=1 is too small",
                }
            write_job(sweep, num, overrides, None if num == 11 else metrics)
            num += 1
    (sweep / "multirun.yaml").write_text("hydra: {}\n")
    return sweep


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def assert_png(path: Path) -> None:
    assert path.is_file(), path
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100


def test_summary_has_one_row_per_job_in_job_order_with_overrides_as_columns(fake_sweep, capsys):
    assert summarize_main([str(fake_sweep)]) == 0
    rows = read_csv(fake_sweep / "summary.csv")
    assert [r["job"] for r in rows] == [str(i) for i in range(12)]
    for key in ("optim", "model.num_quantizers", "data", "status", "error", "step", "val/mpjpe_mm"):
        assert key in rows[0], key
    assert {"val/usage_q5", "val/perplexity_q0", "val/mpjpe_mm_depth6"} <= set(rows[0])
    assert rows[4]["model.num_quantizers"] == "5" and rows[4]["optim"] == "adamw"
    assert float(rows[4]["val/mpjpe_mm"]) == pytest.approx(55.0)
    assert rows[3]["status"] == "failed" and rows[3]["error"] == "ValueError: num_embeddings=1 is too small"
    assert rows[11]["status"] == "missing" and rows[11]["val/mpjpe_mm"] == ""
    out = capsys.readouterr().out
    assert "summary.md" in out and "2 failed" in out


def test_summary_md_marks_failed_jobs_and_plots_are_valid_pngs(fake_sweep):
    assert summarize_main([str(fake_sweep), "--quiet"]) == 0
    md = (fake_sweep / "summary.md").read_text()
    failed_row = next(line for line in md.splitlines() if line.startswith("| 3 |"))
    assert "**FAILED**" in failed_row and "num_embeddings=1 is too small" in failed_row
    missing_row = next(line for line in md.splitlines() if line.startswith("| 11 |"))
    assert "**MISSING**" in missing_row
    ok_row = next(line for line in md.splitlines() if line.startswith("| 0 |"))
    assert "FAILED" not in ok_row and "**51**" in ok_row  # the best job is bold
    assert "`data=synthetic`" in md  # constant overrides listed once, not as a column
    for name in ("mpjpe_vs_optim.png", "mpjpe_vs_model_num_quantizers.png", "rate_distortion.png"):
        assert_png(fake_sweep / name)
        assert f"({name})" in md
    assert not list(fake_sweep.glob(".*.tmp"))


def test_summarize_fails_with_one_clear_line_without_jobs(tmp_path, capsys):
    assert summarize_main([str(tmp_path / "nope")]) != 0
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert summarize_main([str(tmp_path / "empty")]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no jobs" in err and "metrics.json" in err


def test_summarize_imports_nothing_of_the_model_or_torch():
    code = "import sys, motion_rvq.summarize; print(sorted(m for m in ('torch', 'lightning', 'motion_rvq.model') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.fixture
def real_sweep(smoke_sweep, tmp_path) -> Path:
    """A copy of the session's real two-job sweep through the training command (smoke_sweep,
    tests/shared_runs.py: model.num_quantizers=1,2), for the summary to write into."""
    return copy_run(smoke_sweep[1], tmp_path / "sweep")


def test_a_real_sweep_is_summarised_end_to_end(real_sweep, commands):
    commands("motion-rvq-summarize", str(real_sweep))
    rows = read_csv(real_sweep / "summary.csv")
    assert [(r["job"], r["model.num_quantizers"], r["status"]) for r in rows] == [
        ("0", "1", "completed"),
        ("1", "2", "completed"),
    ]
    assert all(float(r["val/mpjpe_mm"]) > 0 for r in rows) and rows[1]["val/mpjpe_mm_depth2"] != ""
    assert_png(real_sweep / "mpjpe_vs_model_num_quantizers.png")
    assert_png(real_sweep / "rate_distortion.png")


# ----------------------------------------------------------------------------- render


@pytest.fixture(scope="module")
def features_file(tmp_path_factory) -> tuple[Path, int]:
    joints = generate_motion("walk", np.random.default_rng(0), 25)
    features = joints_to_features(joints)  # (24, 263)
    path = tmp_path_factory.mktemp("render") / "walk.npy"
    np.save(path, features)
    return path, len(features)


def gif_frames(path: Path) -> int:
    with Image.open(path) as im:
        assert im.format == "GIF"
        return im.n_frames


def test_a_gif_from_features_has_one_frame_per_motion_frame(features_file, tmp_path, capsys):
    path, frames = features_file
    out = tmp_path / "walk.gif"
    assert render_main(["--features", str(path), "--out", str(out), "--fps", "10"]) == 0
    assert gif_frames(out) == frames
    with Image.open(out) as im:
        assert im.info["duration"] == 100  # 10 fps
    assert "wrote" in capsys.readouterr().out


def test_a_gif_from_joints_with_fixed_bounds(tmp_path):
    joints = generate_motion("jump", np.random.default_rng(1), 12)
    np.save(tmp_path / "j.npy", joints)
    assert (
        render_main(
            ["--joints", str(tmp_path / "j.npy"), "--out", str(tmp_path / "j.gif"), "--fixed", "--no-mp4"]
        )
        == 0
    )
    assert gif_frames(tmp_path / "j.gif") == 12


@pytest.mark.parametrize(
    ("make", "args", "message"),
    [
        (None, ["--features", "{d}/missing.npy"], "missing.npy: no such file"),
        (np.zeros((10, 5), np.float32), ["--features", "{f}"], "got shape (10, 5)"),
        (np.zeros((10, 22, 2)), ["--joints", "{f}"], "expected (T, J, 3)"),
        (np.full((4, 263), np.nan, np.float32), ["--features", "{f}"], "NaN"),
        (np.zeros((2, 4), np.int16), ["--tokens", "{f}"], "--tokens needs --ckpt"),
        (None, [], "give exactly one motion"),
    ],
)
def test_bad_inputs_exit_non_zero_naming_the_problem(tmp_path, capsys, make, args, message):
    f = tmp_path / "bad.npy"
    if make is not None:
        np.save(f, make)
    argv = [a.format(d=tmp_path, f=f) for a in args] + ["--out", str(tmp_path / "o.gif")]
    assert render_main(argv) != 0
    err = capsys.readouterr().err
    assert message in err and err.startswith("motion-rvq-render: error:")
    assert not (tmp_path / "o.gif").exists()


def test_an_out_path_that_cannot_be_written_is_named_before_rendering_and_gif_keeps_its_case(
    features_file, tmp_path, capsys
):
    """--out naming a directory, or under a file: one line (a traceback came after the whole
    render); --out X.GIF writes X.GIF, not X.gif."""
    path, _ = features_file
    (tmp_path / "isdir.gif").mkdir()
    (tmp_path / "afile").write_text("x")
    for out, message in [
        ("isdir.gif", "isdir.gif is a directory"),
        ("afile/x.gif", "afile is a file, not a folder"),
    ]:
        assert render_main(["--features", str(path), "--out", str(tmp_path / out), "--no-mp4"]) == 2
        assert message in capsys.readouterr().err
    assert render_main(["--features", str(path), "--out", str(tmp_path / "X.GIF"), "--no-mp4"]) == 0
    assert [p.name for p in tmp_path.glob("X.*")] == ["X.GIF"]


def test_a_file_that_is_not_npy_is_named(tmp_path, capsys):
    (tmp_path / "x.npy").write_text("not an array")
    assert render_main(["--features", str(tmp_path / "x.npy"), "--out", str(tmp_path / "o.gif")]) != 0
    assert f"--features {tmp_path / 'x.npy'}: not a readable .npy" in capsys.readouterr().err


def test_ground_truth_beside_reconstruction_and_decoded_tokens(smoke_sweep, data_cache, tmp_path):
    from motion_rvq import inference  # the project's own module: a broken import fails the test

    ckpt = smoke_sweep[1] / "1" / "checkpoints" / "last.ckpt"
    data_dir = data_cache / "synthetic"
    name = (data_dir / "val.txt").read_text().split()[0]
    short_dir = tmp_path / "short"  # a dataset layout holding the first 20 frames, to render fast
    (short_dir / "new_joint_vecs").mkdir(parents=True)
    np.save(short_dir / "new_joint_vecs" / "m.npy", np.load(data_dir / "new_joint_vecs" / f"{name}.npy")[:20])
    out = tmp_path / "cmp.gif"
    argv = ["--ckpt", str(ckpt), "--data-dir", str(short_dir), "--name", "m", "--out", str(out), "--no-mp4"]
    assert render_main(argv) == 0
    assert gif_frames(out) == 20
    with Image.open(out) as im:
        assert im.size[0] > 1.5 * im.size[1]  # two panels side by side
    assert render_main([*argv[:-3], "--name", "nope", "--out", str(out)]) != 0

    tokenizer = inference.load_tokenizer(ckpt)
    features = np.load(data_dir / "new_joint_vecs" / f"{name}.npy")[:16]
    tokens = tokenizer.encode(features).numpy().astype(np.int16)  # (2, 4)
    np.save(tmp_path / "tok.npy", tokens)
    out = tmp_path / "tok.gif"
    assert (
        render_main(
            ["--tokens", str(tmp_path / "tok.npy"), "--ckpt", str(ckpt), "--out", str(out), "--no-mp4"]
        )
        == 0
    )
    assert gif_frames(out) == tokens.shape[1] * tokenizer.downsampling_ratio
    tok_args = ["--tokens", str(tmp_path / "tok.npy"), "--ckpt", str(ckpt), "--no-mp4"]
    assert render_main([*tok_args, "--length", "15", "--out", str(out)]) == 0
    assert gif_frames(out) == 15  # the motion's frames, index.json's length: not the decoded padding
    assert render_main([*tok_args, "--length", "17", "--out", str(out)]) == 2
