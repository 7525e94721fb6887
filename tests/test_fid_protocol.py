"""The text-to-motion evaluation set and the FID protocol of motion-rvq-eval."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from motion_rvq.eval_set import caption_tags, eval_set


def _motions(lengths: list[int], dim: int = 5) -> list[np.ndarray]:
    return [np.full((n, dim), float(i), dtype=np.float32) for i, n in enumerate(lengths)]


def test_without_texts_every_motion_is_one_entry() -> None:
    names, motions = ["a", "b"], _motions([50, 60])
    out = eval_set(names, motions, min_length=40, texts_dir=None)
    assert out.names == names and out.num_clips == 0 and out.skipped == []


def test_tagged_captions_add_sub_clips_and_the_whole_motion_needs_an_untagged_one(tmp_path: Path) -> None:
    texts = tmp_path / "texts"
    texts.mkdir()
    # a: one untagged caption, one tagged 1.0-4.0 s (frames 20..80: 60 frames, kept)
    (texts / "a.txt").write_text("a man walks#a/DET#0.0#0.0\nhe turns#he/PRON#1.0#4.0\n")
    # b: only tagged captions: the whole motion is not an entry; 0.5-2.0 s = 30 frames < 40, dropped
    (texts / "b.txt").write_text("jumps#x#0.5#2.0\nruns#x#nan#nan\n")
    (texts / "c.txt").write_text("spins#x#2.0#6.0\n")
    names, motions = ["a", "b", "c"], _motions([150, 120, 190])
    out = eval_set(names, motions, min_length=40, texts_dir=texts)
    assert out.names == ["a#20-80", "a", "b", "c#40-120"]  # b's nan tags count as untagged
    assert [len(m) for m in out.motions] == [60, 150, 120, 80]
    assert out.num_clips == 2
    np.testing.assert_array_equal(out.motions[0], motions[0][20:80])


def test_non_finite_motions_are_left_out_by_name() -> None:
    motions = _motions([50, 60, 70])
    motions[1][3, 2] = np.nan
    motions[2][0, 0] = np.inf
    out = eval_set(["a", "b", "c"], motions, min_length=40)
    assert out.names == ["a"] and out.skipped == ["b", "c"]


def test_a_bad_caption_line_names_the_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "x.txt"
    bad.write_text("ok#t#0#0\nno tags here\n")
    with pytest.raises(ValueError, match=r"x\.txt, line 2: expected 'caption#tokens#start#end'"):
        caption_tags(bad)
    bad.write_text("ok#t#zero#1\n")
    with pytest.raises(ValueError, match=r"line 1: the start and end tags 'zero', '1' are not numbers"):
        caption_tags(bad)


# --------------------------------------------------------------------------- the protocol
import torch  # noqa: E402

from motion_rvq.evaluator import T2MEvaluator, random_modules  # noqa: E402
from motion_rvq.fid import interval95  # noqa: E402
from motion_rvq.inference import Tokenizer  # noqa: E402
from motion_rvq.protocol import UNIT, EvalConfigError, evaluate_motions, random_crops  # noqa: E402

DIM = 263


class IdentityCodec(torch.nn.Module):
    """A tokenizer whose reconstruction is its input (one layer of all-zero tokens; decoding
    gives back the last input encoded): the FID protocol's zero point."""

    num_quantizers = 1
    downsampling_ratio = 4

    def __init__(self) -> None:
        super().__init__()
        self.quantizer = torch.nn.Module()
        self.quantizer.num_embeddings = 8
        self._last: torch.Tensor | None = None

    def forward(self, x, mask=None):
        return x.clone(), [torch.zeros(x.shape[0], x.shape[2] // 4, dtype=torch.long)], torch.zeros(())

    def encode_to_tokens(self, x, mask=None):
        self._last = x
        return [torch.zeros(x.shape[0], x.shape[2] // 4, dtype=torch.long)]

    def decode_from_tokens(self, tokens, *, check_values=True):
        assert self._last is not None
        return self._last


@pytest.fixture(scope="module")
def evaluator() -> T2MEvaluator:
    """The t2m evaluator's architecture with random weights and meta stats unlike any data's."""
    g = np.random.default_rng(5)
    mean = g.normal(0, 0.5, DIM).astype(np.float32)
    std = g.uniform(0.2, 2.0, DIM).astype(np.float32)
    ev = T2MEvaluator("t2m", mean, std)
    modules = random_modules("t2m", seed=1)
    for key in ("movement_encoder", "motion_encoder"):
        getattr(ev, key).load_state_dict(modules[key].state_dict())
    return ev


def _raw_motions(n: int, seed: int = 0, longest: int = 72) -> list[np.ndarray]:
    """`n` smooth raw motions of 40 to `longest` frames (short: the evaluator's GRU costs per frame)."""
    g = np.random.default_rng(seed)
    out = []
    for length in g.integers(40, longest + 1, n):
        t = np.arange(length)[:, None]
        out.append(np.sin(t * g.uniform(0.02, 0.3, DIM) + g.uniform(0, 6, DIM)) * g.uniform(0.1, 1, DIM))
    return [m.astype(np.float32) for m in out]


def _identity(mean, std) -> Tokenizer:
    return Tokenizer(IdentityCodec(), torch.as_tensor(mean).float(), torch.as_tensor(std).float(), {}, "id")


@pytest.mark.parametrize("protocol", ["momask", "t2mgpt"])
def test_an_identity_tokenizer_gives_fid_zero_and_the_real_diversity(evaluator, protocol) -> None:
    motions = _raw_motions(140)
    if protocol == "momask":  # the decoder's padding is zero in the tokenizer's space: the same stats
        tok = _identity(evaluator.mean, evaluator.std)
    else:  # each crop alone, zero-padded: any tokenizer stats convert back exactly
        tok = _identity(torch.randn(DIM) * 0.3, torch.rand(DIM) + 0.5)
    r = evaluate_motions(tok, motions, repeats=1, protocol=protocol, evaluator=evaluator, seed=3)
    assert r["samples_per_repeat"] == 128  # floor(140 / 32) * 32
    assert abs(r["fid"]) < 1e-4 and r["mpjpe_mm"] < 1e-3
    assert r["diversity"] == pytest.approx(r["diversity_real"], rel=1e-6) and r["diversity"] > 0


def test_with_equal_statistics_the_renormalisation_is_the_identity(evaluator) -> None:
    tok = _identity(evaluator.mean, evaluator.std)
    x = torch.randn(3, 20, DIM)
    np.testing.assert_allclose(evaluator.normalize(tok.denormalize(x)), x, atol=1e-5)


def test_fid_grows_with_the_reconstruction_error(evaluator) -> None:
    motions = _raw_motions(40, seed=1, longest=48)
    fids = []
    for scale in (0.05, 0.3):
        tok = Tokenizer(_Noisy(scale), evaluator.mean.clone(), evaluator.std.clone(), {}, "noisy")
        fids.append(evaluate_motions(tok, motions, repeats=1, protocol="t2mgpt", evaluator=evaluator)["fid"])
    assert 0 < fids[0] < fids[1]


class _Noisy(IdentityCodec):
    """The input plus fixed-seed noise of `scale` (a reconstruction with a known error)."""

    def __init__(self, scale: float) -> None:
        super().__init__()
        self.scale = scale

    def forward(self, x, mask=None):
        g = torch.Generator().manual_seed(0)
        noisy = x + self.scale * torch.randn(x.shape, generator=g)
        return noisy, [torch.zeros(x.shape[0], x.shape[2] // 4, dtype=torch.long)], torch.zeros(())


def test_the_loader_crops_as_the_evaluation_loaders_do() -> None:
    g = np.random.default_rng(0)
    lengths = g.integers(40, 200, 20000)
    starts, crops = random_crops(lengths, 196, g)
    assert (crops % UNIT == 0).all() and (crops <= 196).all() and (crops >= UNIT).all()
    assert (starts >= 0).all() and (starts + crops <= lengths).all()
    shorter = crops < np.minimum(lengths, 196) // UNIT * UNIT
    assert shorter.mean() == pytest.approx(1 / 3, abs=0.015)


def test_the_protocol_needs_an_evaluator_and_one_whole_batch(evaluator) -> None:
    tok = _identity(evaluator.mean, evaluator.std)
    with pytest.raises(EvalConfigError, match=r"eval\.protocol=momask needs the text-to-motion evaluator"):
        evaluate_motions(tok, _raw_motions(40), protocol="momask")
    with pytest.raises(EvalConfigError, match=r"whole batches of batch_size=32 .* only 20 motions"):
        evaluate_motions(tok, _raw_motions(20), protocol="t2mgpt", evaluator=evaluator)
    noisy = Tokenizer(_Noisy(0.1), evaluator.mean.clone(), evaluator.std.clone(), {}, "noisy")
    r = evaluate_motions(
        noisy, _raw_motions(33, longest=44), repeats=2, protocol="t2mgpt", evaluator=evaluator
    )
    assert r["diversity"] is None and "more than 100" in r["diversity_note"]
    assert r["samples_per_repeat"] == 32 and len(r["fid_repeats"]) == 2
    assert r["fid_repeats"][0] != r["fid_repeats"][1]  # each repeat draws its own crops and batch
    assert r["fid_ci95"] == pytest.approx(interval95(r["fid_repeats"])) and r["fid_ci95"] > 0


# --------------------------------------------------------------------------- the commands
@pytest.fixture(scope="module")
def evaluator_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoints/ folder as users download it, with a random t2m evaluator."""
    from motion_rvq.evaluator import write_random_evaluator_dir

    root = tmp_path_factory.mktemp("t2m-evaluator")
    write_random_evaluator_dir(root, "t2m", seed=2)
    return root


def test_val_fid_picks_the_best_checkpoint_and_eval_reports_fid_and_diversity(
    commands, tiny_training, evaluator_dir: Path, tmp_path: Path
) -> None:
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train = commands(
        "motion-rvq-train", *tiny_training, "trainer.max_steps=8", "trainer.val_check_interval=2",
        f"evaluator.dir={evaluator_dir}", "evaluator.every_n_val=2", "callbacks.checkpoint.monitor=val/fid",
    )  # fmt: skip
    run = train.run_dir
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["status"] == "completed" and metrics["val/fid"] > 0
    events = EventAccumulator(str(next((run / "tensorboard").rglob("events.out.*")))).Reload()
    fid = {e.step: e.value for e in events.Scalars("val/fid")}
    assert sorted(fid) == [2, 6]  # every second validation of 2, 4, 6, 8
    best = [p.name for p in (run / "checkpoints").glob("best-*.ckpt")]
    assert best == [f"best-step{min(fid, key=fid.get):06d}.ckpt"]

    ckpt = run / "checkpoints" / "last.ckpt"
    ev = commands(
        "motion-rvq-eval", f"ckpt_path={ckpt}", "split=train", "repeats=2", f"evaluator.dir={evaluator_dir}"
    )
    result = json.loads((ev.run_dir / "eval.json").read_text())
    assert result["protocol"] == "momask" and result["evaluator_dataset"] == "t2m"
    assert (
        result["samples_per_repeat"] == result["num_motions"] // 32 * 32 and len(result["fid_repeats"]) == 2
    )
    assert result["fid"] > 0 and result["diversity"] is None  # fewer than 101 samples
    assert {"mpjpe_mm", "pa_mpjpe_mm", "accel_error_mm", "fid_ci95"} <= set(result)
    assert f"FID {result['fid']:.3f}" in ev.stdout and "protocol=momask" in ev.stdout

    # a motion with NaN is left out by name, and FID stays a number
    data, clean_count = Path(result["data_dir"]), result["num_motions"]
    bad_data = tmp_path / "with-nan"
    shutil.copytree(data, bad_data)
    name = (bad_data / "train.txt").read_text().split()[0]
    motion = np.load(bad_data / "new_joint_vecs" / f"{name}.npy")
    motion[5, 7] = np.nan
    np.save(bad_data / "new_joint_vecs" / f"{name}.npy", motion)
    ev = commands(
        "motion-rvq-eval", f"ckpt_path={ckpt}", "split=train", "repeats=1", f"evaluator.dir={evaluator_dir}",
        f"data.data_dir={bad_data}",
    )  # fmt: skip
    result = json.loads((ev.run_dir / "eval.json").read_text())
    assert any(name in line for line in result["skipped_files"]) and name in ev.stderr
    assert np.isfinite(result["fid"]) and result["num_motions"] == clean_count - 1


def test_a_wrong_evaluator_dir_is_one_line_naming_the_file(commands, tmp_path: Path) -> None:
    from motion_rvq.evaluator import write_random_evaluator_dir

    write_random_evaluator_dir(tmp_path / "kit-only", "kit", seed=0)
    proc = commands(
        "motion-rvq-train", "data=synthetic", "trainer.max_steps=1", f"evaluator.dir={tmp_path / 'kit-only'}",
        check=False,
    )  # fmt: skip
    assert proc.returncode == 1
    expected = str(tmp_path / "kit-only" / "t2m" / "text_mot_match" / "model" / "finest.tar")
    assert f"the weights not found: expected the file {expected}" in proc.stderr
