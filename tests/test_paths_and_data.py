"""Paths and data: motion names never leave their directory, every command writes only under the
directory it was given, built data says where it goes, eval and tokenize read the checkpoint's own
training data, the Tokenizer's way back, bad-file reports and the default loader workers.

One tiny training (the console script, from an empty directory) serves the tests that need a
checkpoint; the others write small HumanML3D-layout directories by hand.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from datamodules.dataset import MotionDataError
from datamodules.names import name_problem

TRAIN = ["debug=smoke", "trainer.max_steps=4", "trainer.val_check_interval=4", "callbacks.progress_bar=none"]
DIM = 263
# Names that must never become paths, as they would stand in a split file (ABS: an absolute path
# to a real motion file, filled in by the test).
ESCAPING = ["../../outside/evil", "ABS", "sub/evil", "sub\\evil", "..", ".", "..npy", "evil\0x"]


def files_under(root: Path) -> dict[Path, bytes]:
    """Every regular file under `root` with its contents (to see what a command changed)."""
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and not p.is_symlink()}


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line, got {len(lines)}:\n{text}"
    return lines[0]


def write_plain_data(root: Path, names: dict[str, list[str]], frames: int = 60) -> Path:
    """A HumanML3D-layout directory without Mean/Std (so that setup would write them)."""
    rng = np.random.default_rng(0)
    (root / "new_joint_vecs").mkdir(parents=True)
    for split, listed in names.items():
        for name in listed:
            np.save(
                root / "new_joint_vecs" / f"{name}.npy", rng.normal(size=(frames, DIM)).astype(np.float32)
            )
        (root / f"{split}.txt").write_text("".join(f"{n}\n" for n in listed))
    return root


def split_line(name: str, source: Path) -> str:
    """A split file's line for `name` (ABS: the absolute path of `source` without .npy)."""
    return str(source.with_suffix("")) if name == "ABS" else name


def make_plain(root: Path) -> Path:
    """root/data/plain, three motions a split, and root/data/outside/evil.npy a real motion."""
    data = write_plain_data(
        root / "data" / "plain", {s: [f"{s}{i}" for i in range(3)] for s in ("train", "val", "test")}
    )
    outside = root / "data" / "outside"  # what data/plain/new_joint_vecs/../../outside/evil.npy is
    outside.mkdir()
    shutil.copy(data / "new_joint_vecs" / "train0.npy", outside / "evil.npy")
    return data


@pytest.fixture
def plain(tmp_path: Path) -> Path:
    return make_plain(tmp_path)


# ------------------------------------------------------------------------- names


@pytest.mark.parametrize("name", ["000001", "M000001", "a.b", "walk_01-left", "x y"])
def test_plain_motion_names_pass(name):
    assert name_problem(name) is None


@pytest.mark.parametrize("name", ["", "/abs", "a/b", "a\\b", ".", "..", "a\0b"])
def test_names_with_path_parts_are_refused(name):
    assert name_problem(name) is not None


@pytest.mark.parametrize("policy", ["error", "skip"])
@pytest.mark.parametrize("name", ESCAPING)
def test_a_split_name_that_escapes_is_an_error_naming_file_line_and_name(plain, name, policy):
    from datamodules import MotionDataModule

    split = ("train", "val")[ESCAPING.index(name) % 2]  # both splits of setup("fit")
    line = split_line(name, plain / "new_joint_vecs" / "test0.npy")
    (plain / f"{split}.txt").write_text(f"{split}0\n{line}\n{split}1\n")
    before = files_under(plain.parent)
    dm = MotionDataModule(plain, batch_size=2, on_bad_file=policy)
    with pytest.raises(MotionDataError) as info:
        dm.setup("fit")
    message = str(info.value)
    assert f"split file {plain / f'{split}.txt'}, line 2: motion name" in message
    assert repr(line.removesuffix(".npy"))[:40] in message and "not a plain file name" in message
    assert files_under(plain.parent) == before  # no Mean.npy / Std.npy written, nothing changed
    assert not (plain / "Mean.npy").exists()


@pytest.fixture(scope="module")
def refusals(commands, tmp_path_factory) -> dict:
    """The training command refusing its data, both at once (each from its own empty directory):
    `plain` data whose train split names ../../outside/evil, and a data dir whose parent does
    not exist."""
    root = tmp_path_factory.mktemp("refusals")
    plain, missing = make_plain(root / "escaping"), root / "missing" / "no" / "such" / "synthetic"
    (plain / "train.txt").write_text("train0\n../../outside/evil\n")
    before = files_under(plain.parent)
    escaping, no_parent = commands.together(
        ("motion-rvq-train", *TRAIN, "data.builder=null", f"data.data_dir={plain}"),
        ("motion-rvq-train", *TRAIN, f"data.data_dir={missing}"),
        check=False,
    )
    return {
        "plain": plain,
        "before": before,
        "escaping": escaping,
        "missing": missing,
        "no_parent": no_parent,
    }


def test_train_refuses_an_escaping_split_name_in_one_line(refusals):
    plain, ran = refusals["plain"], refusals["escaping"]
    assert ran.returncode != 0
    line = one_line(ran.stderr)
    assert f"{plain / 'train.txt'}, line 2" in line and "'../../outside/evil'" in line, line
    assert files_under(plain.parent) == refusals["before"]
    assert not list(ran.cwd.glob("outputs/**/*.ckpt"))


# ------------------------------------------------------------------------- a checkpoint


@pytest.fixture(scope="module")
def trained(commands, tmp_path_factory) -> dict:
    """A tiny synthetic training run by the console script, its data built into a new directory."""
    root = tmp_path_factory.mktemp("trained")
    cache, data = root / "cache", root / "fresh" / "synthetic"
    data.parent.mkdir()
    ran = commands(
        "motion-rvq-train", *TRAIN, f"data.data_dir={data}", env={"MOTION_RVQ_DATA_DIR": str(cache)}
    )
    (ckpt,) = ran.cwd.glob("outputs/*/*/checkpoints/last.ckpt")
    return {"root": root, "data": data, "ckpt": ckpt, "cache": cache, "output": ran.stdout + ran.stderr}


def test_a_relative_data_dir_is_kept_absolute_so_the_run_resumes_from_anywhere(commands, tmp_path):
    import torch

    here, elsewhere = tmp_path / "here", tmp_path / "elsewhere"
    here.mkdir(), elsewhere.mkdir()
    ran = commands("motion-rvq-train", *TRAIN, "data=synthetic", "data.data_dir=mydata", cwd=here)
    (run,) = here.glob("outputs/*/*")
    saved = (run / "config.yaml").read_text()
    assert f"data_dir: {here / 'mydata'}\n" in saved, saved
    state = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["hyper_parameters"]["data"]["data_dir"] == str(here / "mydata")
    again = commands("motion-rvq-train", f"resume={run}", "trainer.max_steps=6", cwd=elsewhere)
    assert json.loads((run / "metrics.json").read_text())["step"] == 6, ran.stderr + again.stderr


def test_a_resume_whose_data_statistics_changed_is_refused_naming_them(commands, tmp_path):
    """Std.npy rewritten between a run and its resume: the data would be normalised by the new
    statistics and the checkpoint's reconstructions read back by its old ones; one line naming
    the files, the run's record untouched."""
    ran = commands("motion-rvq-train", *TRAIN, "data=synthetic", f"data.data_dir={tmp_path / 'data'}")
    record = (ran.run_dir / "metrics.json").read_text()
    std = tmp_path / "data" / "Std.npy"
    np.save(std, np.load(std) * 3)
    again = commands("motion-rvq-train", f"resume={ran.run_dir}", "trainer.max_steps=6", check=False)
    assert again.returncode == 1
    line = one_line(again.stderr)
    assert "(Mean.npy, Std.npy in data.data_dir) are not the checkpoint's: std (by up to" in line
    assert "last.ckpt" in line and (ran.run_dir / "metrics.json").read_text() == record


def test_building_the_data_says_where_on_first_use(trained):
    assert f"building the synthetic data in {trained['data']} (first use)" in trained["output"]
    assert (trained["data"] / "builder.json").is_file()
    assert not trained["cache"].exists()  # built where data.data_dir said, nothing in the cache


def test_a_data_dir_whose_parent_does_not_exist_is_rejected_before_training(refusals):
    missing, ran = refusals["missing"], refusals["no_parent"]
    assert ran.returncode != 0
    line = one_line(ran.stderr)
    assert f"data.data_dir='{missing}'" in line and "nor its parent" in line, line
    assert not missing.parent.parent.exists()  # .../missing/no
    assert not list(ran.cwd.glob("outputs/**/*.ckpt"))


def test_eval_and_tokenize_reject_it_too_and_so_does_a_climb_out_of_the_cache(compose, data_cache, tmp_path):
    from motion_rvq.config.schema import ConfigError
    from motion_rvq.runs.data import make_datamodule

    for data_dir in (tmp_path / "no" / "such" / "demo", f"{data_cache}/../../no-such-{tmp_path.name}/x/demo"):
        for config in ("eval", "tokenize"):
            cfg = compose(config, f"data.data_dir={data_dir}", outside_run=True)
            with pytest.raises(ConfigError, match=r"^data\.data_dir=.*nor its parent"):
                make_datamodule(cfg)
    assert (
        not (tmp_path / "no").exists()
        and not (data_cache.parent.parent / f"no-such-{tmp_path.name}").exists()
    )


def bad_copy(trained: dict, tmp_path: Path, line: str) -> Path:
    """A plain (builder-less) copy of the trained data with `line` added to its test split, and
    tmp_path/outside/evil.npy a real motion (where `../../outside/evil` would lead)."""
    data = tmp_path / "bad"
    shutil.copytree(trained["data"], data)
    (data / "builder.json").unlink()
    names = (data / "test.txt").read_text().split()
    (tmp_path / "outside").mkdir()
    shutil.copy(data / "new_joint_vecs" / f"{names[0]}.npy", tmp_path / "outside" / "evil.npy")
    (data / "test.txt").write_text(f"{names[0]}\n{line}\n")
    return data


def test_eval_and_tokenize_refuse_an_escaping_split_name_and_write_nothing(compose, trained, tmp_path):
    from motion_rvq.cli.eval import run_eval
    from motion_rvq.cli.tokenize import run_tokenize

    data = bad_copy(trained, tmp_path, "../../outside/evil")
    out = tmp_path / "tok" / "O"  # O/../../outside/evil.npy is tmp_path/outside/evil.npy, a real motion
    common = ["data=synthetic", "data.builder=null", f"data.data_dir={data}", f"ckpt_path={trained['ckpt']}"]
    before = files_under(tmp_path)
    expected = f"{data / 'test.txt'}, line 2: motion name '../../outside/evil' is not a plain file name"
    with pytest.raises(MotionDataError, match=re.escape(expected)):
        run_eval(compose("eval", *common, "repeats=1", outside_run=True), tmp_path / "eval")
    with pytest.raises(MotionDataError, match=re.escape(expected)):
        run_tokenize(compose("tokenize", *common, f"out_dir={out}", outside_run=True))
    assert files_under(tmp_path) == before and not out.exists() and not (tmp_path / "eval").exists()


def test_tokenize_never_overwrites_a_source_motion(compose, trained, tmp_path):
    from motion_rvq.cli.tokenize import run_tokenize
    from motion_rvq.protocol import EvalConfigError

    data = bad_copy(trained, tmp_path, "placeholder")
    first = (data / "test.txt").read_text().split()[0]
    source = data / "new_joint_vecs" / f"{first}.npy"
    common = ["data=synthetic", "data.builder=null", f"data.data_dir={data}", f"ckpt_path={trained['ckpt']}"]
    before = files_under(tmp_path)
    # an absolute name in the split file: the output would have been the source file itself
    (data / "test.txt").write_text(f"{source.with_suffix('')}\n")
    with pytest.raises(MotionDataError, match=r"line 1: motion name .*path separator"):
        run_tokenize(compose("tokenize", *common, f"out_dir={tmp_path / 'O'}", outside_run=True))
    (data / "test.txt").write_text(f"{first}\n")
    before[data / "test.txt"] = (data / "test.txt").read_bytes()
    # out_dir = the motion directory: each output would be the file it is computed from
    with pytest.raises(EvalConfigError, match=r"^out_dir=.*is the motion file"):
        run_tokenize(compose("tokenize", *common, f"out_dir={data / 'new_joint_vecs'}", outside_run=True))
    # a symbolic link in out_dir that leads outside it
    out = tmp_path / "O"
    out.mkdir()
    (out / f"{first}.npy").symlink_to(tmp_path / "outside" / "evil.npy")
    with pytest.raises(EvalConfigError, match=r"^out_dir=.*outside out_dir"):
        run_tokenize(compose("tokenize", *common, f"out_dir={out}", outside_run=True))
    assert files_under(tmp_path) == before


def nan_copy(trained: dict, tmp_path: Path) -> tuple[Path, Path]:
    """bad_copy's data with three good test motions and, second, one with a NaN: (data, its file)."""
    data = bad_copy(trained, tmp_path, "placeholder")
    names = sorted(p.stem for p in (data / "new_joint_vecs").glob("*.npy"))[:3]
    motion = np.load(data / "new_joint_vecs" / f"{names[0]}.npy")
    motion[5, 7] = np.nan
    bad = data / "new_joint_vecs" / "with_nan.npy"
    np.save(bad, motion)
    (data / "test.txt").write_text("\n".join([names[0], "with_nan", *names[1:]]) + "\n")
    return data, bad


def test_a_bad_motion_file_stops_tokenize_with_out_dir_as_it_was(compose, trained, tmp_path):
    """Every motion is tokenized into a staging directory before any file of out_dir changes: a
    failure on the second motion leaves an earlier run's tokens and index.json as they were, and a
    new out_dir is not created."""
    from motion_rvq.cli.tokenize import run_tokenize

    data, bad = nan_copy(trained, tmp_path)
    common = ["data=synthetic", "data.builder=null", f"data.data_dir={data}", f"ckpt_path={trained['ckpt']}"]
    out = tmp_path / "O"
    (data / "test.txt").write_text((data / "test.txt").read_text().replace("with_nan\n", ""))
    run_tokenize(compose("tokenize", *common, f"out_dir={out}", outside_run=True))
    before = files_under(out)
    assert len(before) == 4 and (out / "index.json") in before  # three motions and the index
    (data / "test.txt").write_text("with_nan\n" + (data / "test.txt").read_text())
    expected = f"motion file {bad} cannot be read: contains NaN"
    for target in (out, tmp_path / "new"):
        with pytest.raises(
            MotionDataError, match=re.escape(expected) + r".*left as it was.*on_bad_file=skip"
        ):
            run_tokenize(compose("tokenize", *common, f"out_dir={target}", outside_run=True))
    assert files_under(out) == before and sorted(out.iterdir()) == sorted(before)  # no staging left
    assert not (tmp_path / "new").exists()


def test_tokenize_with_on_bad_file_skip_leaves_the_bad_file_out_by_name(compose, trained, tmp_path):
    from motion_rvq.cli.tokenize import run_tokenize

    data, bad = nan_copy(trained, tmp_path)
    common = ["data=synthetic", "data.builder=null", f"data.data_dir={data}", f"ckpt_path={trained['ckpt']}"]
    out = tmp_path / "O"
    with pytest.warns(UserWarning, match=r"(?s)left out 1 bad motion file.*with_nan\.npy"):
        index = run_tokenize(
            compose("tokenize", *common, f"out_dir={out}", "data.on_bad_file=skip", outside_run=True)
        )
    listed = (data / "test.txt").read_text().split()
    assert index["names"] == [n for n in listed if n != "with_nan"] and len(index["names"]) == 3
    assert len(index["skipped_files"]) == 1 and str(bad) in index["skipped_files"][0]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [*(f"{n}.npy" for n in index["names"]), "index.json"]
    )
    assert json.loads((out / "index.json").read_text()) == index
    assert index["ckpt_path"] == str(trained["ckpt"].resolve())


def test_tokenize_refuses_an_out_dir_that_is_a_file(compose, trained, tmp_path):
    from motion_rvq.cli.tokenize import run_tokenize
    from motion_rvq.protocol import EvalConfigError

    data, _ = nan_copy(trained, tmp_path)
    (tmp_path / "afile").write_text("mine")
    common = ["data=synthetic", "data.builder=null", f"data.data_dir={data}", f"ckpt_path={trained['ckpt']}"]
    with pytest.raises(EvalConfigError, match=r"^out_dir=.*afile is a file: expected a directory"):
        run_tokenize(compose("tokenize", *common, f"out_dir={tmp_path / 'afile'}", outside_run=True))
    assert (tmp_path / "afile").read_text() == "mine"


@pytest.mark.parametrize("name", [n for n in ESCAPING if n != "..npy"])  # split files drop a .npy, --name not
def test_render_refuses_a_name_with_path_parts(trained, tmp_path, capsys, name):
    from motion_rvq.cli.render import main as render_main

    data = trained["data"]
    real = sorted((data / "new_joint_vecs").glob("*.npy"))[0]
    arg = split_line(name, real)
    if name == "../../outside/evil":  # data/new_joint_vecs/../../outside/evil.npy exists and is valid
        (data.parent / "outside").mkdir(exist_ok=True)
        shutil.copy(real, data.parent / "outside" / "evil.npy")
    out = tmp_path / "cmp.gif"
    code = render_main(
        ["--ckpt", str(trained["ckpt"]), "--data-dir", str(data), "--name", arg, "--out", str(out)]
    )
    assert code == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"motion-rvq-render: error: --name {arg!r}: not a plain motion name"), line
    assert not list(tmp_path.iterdir())


def test_summarize_writes_only_its_files_under_the_sweep_dir(tmp_path, capsys):
    from motion_rvq.cli.summarize import main as summarize_main

    sweep = tmp_path / "deep" / "sweep"
    for num, value in enumerate(("../../../evil", "/tmp/evil", "a/b")):
        job = sweep / str(num)
        (job / ".hydra").mkdir(parents=True)
        overrides = [f"model.num_quantizers={num + 1}", f"+../../x/{num}={value}", f"paths.out={value}"]
        (job / ".hydra" / "overrides.yaml").write_text("".join(f"- '{o}'\n" for o in overrides))
        metrics = {"status": "completed", "step": 1, "val/mpjpe_mm": 10.0 + num, "val/mpjpe_mm_depth1": 20.0}
        (job / "metrics.json").write_text(json.dumps(metrics))
    before = files_under(tmp_path)
    assert summarize_main([str(sweep), "--quiet"]) == 0
    new = set(files_under(tmp_path)) - set(before)
    assert all(path.parent == sweep for path in new), sorted(new)  # no path part of a key or value
    assert {"summary.csv", "summary.md", "rate_distortion.png"} <= {p.name for p in new}
    assert all(p.suffix in (".csv", ".md", ".png") for p in new)
    assert {p: b for p, b in files_under(tmp_path).items() if p in before} == before


# ------------------------------------------------------------------------- the checkpoint's data


def test_eval_defaults_to_the_data_the_checkpoint_was_trained_on(commands, trained, tmp_path):
    other_cache = tmp_path / "cache"  # where data=demo (eval.yaml's default) would be built
    ran = commands("motion-rvq-eval", f"ckpt_path={trained['ckpt']}", "repeats=1",
                   env={"MOTION_RVQ_DATA_DIR": str(other_cache)})  # fmt: skip
    (path,) = ran.cwd.glob("outputs/**/eval.json")
    result = json.loads(path.read_text())
    assert result["data"] == "synthetic" and result["data_dir"] == str(trained["data"])
    assert result["split"] == "test" and "checkpoint's training data" in result["data_source"]
    summary = [line for line in ran.stdout.splitlines() if line.startswith("motion-rvq-eval:")]
    assert len(summary) == 1 and f"data=synthetic ({trained['data']};" in summary[0]
    assert "test split" in summary[0]
    assert not other_cache.exists()


def test_tokenize_defaults_to_it_too_and_an_explicit_data_wins(compose, trained, tmp_path):
    from motion_rvq.cli.tokenize import run_tokenize
    from motion_rvq.inference import load_tokenizer
    from motion_rvq.runs.data import choose_data

    args = [f"ckpt_path={trained['ckpt']}", f"out_dir={tmp_path / 'O'}"]
    index = run_tokenize(compose("tokenize", *args, outside_run=True), overrides=args)
    assert index["data"] == "synthetic" and index["data_dir"] == str(trained["data"])
    assert len(index["names"]) == len((trained["data"] / "test.txt").read_text().split())

    tok = load_tokenizer(trained["ckpt"])
    given = [*args, "data=demo"]
    cfg, data = choose_data(compose("tokenize", *given, outside_run=True), tok, given, "demo")
    assert cfg.data.builder == "demo" and data.name == "demo"
    given = [*args, "data.min_length=50"]  # the checkpoint's data, with this setting on top
    cfg, data = choose_data(compose("tokenize", *given, outside_run=True), tok, given)
    assert (
        cfg.data.data_dir == str(trained["data"]) and cfg.data.min_length == 50 and data.name == "synthetic"
    )


def test_a_checkpoint_copied_away_from_its_run_still_reads_its_own_data(compose, trained, tmp_path):
    from motion_rvq.inference import load_tokenizer
    from motion_rvq.runs.data import choose_data, find_run_config

    lone = tmp_path / "last.ckpt"
    shutil.copy(trained["ckpt"], lone)
    (tmp_path / "config.yaml").write_text("model:\n  num_quantizers: 2\ndata:\n  data_dir: elsewhere\n")
    tok = load_tokenizer(lone)
    assert find_run_config(tok) is None  # a config.yaml of another model is not its run config
    cfg = compose("eval", f"ckpt_path={lone}", outside_run=True)
    chosen, data = choose_data(cfg, tok, [f"ckpt_path={lone}"], "demo")
    assert chosen.data.data_dir == str(trained["data"]) and data.name == "synthetic"
    assert data.source == "the checkpoint's training data"
    moved = [f"ckpt_path={lone}", f"data.data_dir={tmp_path}"]  # its config, another directory
    chosen, data = choose_data(compose("eval", *moved, outside_run=True), tok, moved, "demo")
    assert chosen.data.data_dir == str(tmp_path)
    assert data.source == "the checkpoint's data config, data.data_dir from the command line"


def test_an_older_checkpoint_without_data_or_run_config_falls_back_to_the_default_saying_so(
    compose, trained, tmp_path, caplog
):
    import torch

    from motion_rvq.inference import load_tokenizer
    from motion_rvq.runs.data import choose_data

    checkpoint = torch.load(trained["ckpt"], weights_only=True)
    for key in ("data", "data_name"):  # as motion-rvq-train wrote them before it saved the data
        checkpoint["hyper_parameters"].pop(key)
    lone = tmp_path / "last.ckpt"
    torch.save(checkpoint, lone)
    tok = load_tokenizer(lone)
    cfg = compose("eval", f"ckpt_path={lone}", outside_run=True)
    with caplog.at_level("WARNING"):
        chosen, data = choose_data(cfg, tok, [f"ckpt_path={lone}"], "demo")
    assert chosen.data.builder == "demo" and data.name == "demo" and "no run config" in data.source
    assert "pass data=" in caplog.text


# ------------------------------------------------------------------------- the way back


def test_the_tokenizer_has_tokens_to_features_and_tokens_to_joints_as_methods(trained):
    from motion_rvq.inference import load_tokenizer, tokens_to_features, tokens_to_joints

    tok = load_tokenizer(trained["ckpt"])
    name = (trained["data"] / "test.txt").read_text().split()[0]
    raw = np.load(trained["data"] / "new_joint_vecs" / f"{name}.npy")
    tokens = tok.encode(raw).numpy().astype(np.int16)
    features = tok.tokens_to_features(tokens, length=len(raw))
    assert isinstance(features, np.ndarray) and features.shape == raw.shape
    np.testing.assert_array_equal(features, tokens_to_features(tok, tokens, length=len(raw)))
    np.testing.assert_array_equal(features, tok.decode(tokens).numpy()[: len(raw)])
    assert tok.tokens_to_features(tokens[:2]).shape == (tokens.shape[1] * 4, DIM)
    joints = tok.tokens_to_joints(tokens, length=len(raw))
    assert joints.shape == (len(raw), 22, 3)
    np.testing.assert_array_equal(joints, tokens_to_joints(tok, tokens, length=len(raw)))


@pytest.mark.parametrize(
    ("call", "words"),
    [
        (lambda tok, t, raw: tok.tokens_to_features(t, length=0), ["length=0", "1.."]),
        (lambda tok, t, raw: tok.tokens_to_features(t, length=-3), ["length=-3"]),
        (lambda tok, t, raw: tok.tokens_to_joints(t, length=t.shape[1] * 4 + 1), ["decode to"]),
        (lambda tok, t, raw: tok.tokens_to_features(t, length=2.5), ["length=2.5", "whole number"]),
        (lambda tok, t, raw: tok.decode(t.astype(np.float32) + 0.7), ["float32", "integer"]),
        (lambda tok, t, raw: tok.decode(t[:, :0]), ["n >= 1"]),
        (
            lambda tok, t, raw: tok.encode(np.where(np.arange(len(raw))[:, None] == 3, np.nan, raw)),
            ["NaN", "frame 3"],
        ),
    ],
)
def test_the_tokenizer_refuses_what_it_cannot_honour(trained, call, words):
    from motion_rvq.inference import load_tokenizer

    tok = load_tokenizer(trained["ckpt"])
    name = (trained["data"] / "test.txt").read_text().split()[0]
    raw = np.load(trained["data"] / "new_joint_vecs" / f"{name}.npy")
    with pytest.raises(ValueError) as info:
        call(tok, tok.encode(raw).numpy().astype(np.int16), raw)
    assert all(word in str(info.value) for word in words), str(info.value)


def test_a_checkpoint_path_that_is_no_checkpoint_file_is_named_for_what_it_is(trained, tmp_path):
    import torch

    from motion_rvq.inference import load_tokenizer, resolve_device
    from motion_rvq.training.checkpoints import CheckpointError

    run_dir = trained["ckpt"].parent.parent
    with pytest.raises(
        CheckpointError, match=r"is a directory: expected a \.ckpt file .*checkpoints/last\.ckpt"
    ):
        load_tokenizer(run_dir)
    with pytest.raises(CheckpointError, match=rf"\(such as {run_dir / 'checkpoints' / 'last.ckpt'}\)"):
        load_tokenizer(run_dir / "checkpoints")  # not checkpoints/checkpoints/last.ckpt
    (tmp_path / "notes.txt").write_text("hello\n")
    for text in (tmp_path / "notes.txt", run_dir / "config.yaml", run_dir / "metrics.json"):  # never "pickle"
        with pytest.raises(
            CheckpointError, match=r"neither a zip-format torch file nor a legacy torch pickle"
        ):
            load_tokenizer(text)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device='cuda': no CUDA device is available here"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match=r"device='gpu0'"):
        resolve_device("gpu0")


# ------------------------------------------------------------------------- bad files, workers


def test_several_bad_files_are_separate_clauses(tmp_path):
    from datamodules import MotionDataModule, MotionDataWarning

    data = write_plain_data(
        tmp_path / "d", {s: [f"{s}{i}" for i in range(5)] for s in ("train", "val", "test")}
    )
    np.save(data / "new_joint_vecs" / "train1.npy", np.zeros((0, DIM), np.float32))
    np.save(data / "new_joint_vecs" / "train2.npy", np.zeros((60, 12), np.float32))
    with pytest.raises(MotionDataError) as info:
        MotionDataModule(data, batch_size=2).setup("fit")
    flat = " ".join(str(info.value).split())  # as the command's one-line report shows it
    assert (
        "new_joint_vecs/train1.npy: has 0 frames, expected at least 1; new_joint_vecs/train2.npy: has" in flat
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        MotionDataModule(data, batch_size=2, on_bad_file="skip").setup("fit")
    (warning,) = [w for w in caught if issubclass(w.category, MotionDataWarning)]
    lines = str(warning.message).splitlines()
    assert lines[1].strip().startswith("new_joint_vecs/train1.npy:") and lines[1].endswith(";")
    assert lines[2].strip().startswith("new_joint_vecs/train2.npy:") and lines[2].endswith(".")


def test_num_workers_auto_is_what_the_machine_has_and_an_integer_wins(compose):
    from hydra.utils import instantiate

    from datamodules.samplers import available_cpus, default_num_workers

    expected = max(0, min(4, len(os.sched_getaffinity(0)) - 1))
    assert available_cpus() == len(os.sched_getaffinity(0)) and default_num_workers() == expected
    for data in ("humanml3d", "kit"):
        cfg = compose("train", f"data={data}", outside_run=True)
        assert cfg.data.num_workers == "auto"
        assert instantiate(cfg.data, _convert_="all").num_workers == expected
        cfg = compose("train", f"data={data}", "data.num_workers=3", outside_run=True)
        assert instantiate(cfg.data, _convert_="all").num_workers == 3
    with pytest.raises(MotionDataError, match=r"data\.num_workers='many'"):
        from datamodules import MotionDataModule

        MotionDataModule("unused", num_workers="many")


def test_an_unwritable_data_cache_is_one_line_naming_it_and_the_setting(commands, tmp_path):
    """MOTION_RVQ_DATA_DIR read-only, with the data not built there yet: one line naming the
    folder and what to set (a PermissionError on its lock file said neither). As root, which
    writes anywhere, the command runs without the capability that lets it (setpriv)."""
    import subprocess

    cache = tmp_path / "cache"
    cache.mkdir()
    cache.chmod(0o555)
    argv = commands.argv("motion-rvq-train", *TRAIN)
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root without setpriv: a read-only folder is writable here")
        argv = ["setpriv", "--bounding-set", "-dac_override,-dac_read_search", "--", *argv]
    try:
        ran = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                             env={**os.environ, "MOTION_RVQ_DATA_DIR": str(cache)})  # fmt: skip
    finally:
        cache.chmod(0o755)
    assert ran.returncode == 1
    line = one_line(ran.stderr)
    assert f"cannot build the synthetic data in {cache / 'synthetic'}: {cache}" in line
    assert "is not writable; set MOTION_RVQ_DATA_DIR (the data cache) or data.data_dir" in line
