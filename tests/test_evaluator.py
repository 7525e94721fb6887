"""The T2M evaluator's motion side: the checkpoint's file format and strict, pickle-free loading, the
errors for wrong files and stats, and the embedding's semantics (input order, batching, which
frames and dims it reads), against a plain reference forward of the specification.

The evaluators are random, saved in the real finest.tar format: t2m in torch's zip format, kit in
the legacy one, each written once for the module (~87 MB each). Files that only need to be wrong
hold expanded zero tensors, which torch stores as one element each.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.nn.utils.rnn import pack_padded_sequence

from motion_rvq.evaluator import (
    CHECKPOINT_FILE,
    META_DIR,
    EvaluatorError,
    EvaluatorFiles,
    MovementConvEncoder,
    T2MEvaluator,
    evaluator_files,
    evaluator_meta_std,
    expected_shapes,
    fold_input_embedding,
    load_evaluator,
    meta_std_warning,
    random_modules,
    std_ratios,
    write_random_evaluator_dir,
)
from motion_rvq.features.layout import KIT21_LAYOUT, SMPL22_LAYOUT

T, N = 66, 12  # padded frames (not a multiple of 4), motions in the test batch
# the dataset stats the kit evaluator's meta is derived from
KIT_MEAN = np.linspace(-1, 1, 251, dtype=np.float32)
KIT_STD = np.full(251, 2.0, np.float32)


class NotAStateDict:
    """A custom object: a file holding one needs arbitrary-code unpickling."""


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoints/ folder with a t2m evaluator (zip format) and a kit one (legacy format)."""
    path = tmp_path_factory.mktemp("evaluators")
    write_random_evaluator_dir(path, "t2m", seed=0)
    write_random_evaluator_dir(path, "kit", seed=1, legacy=True, data_mean=KIT_MEAN, data_std=KIT_STD)
    return path


@pytest.fixture(scope="module")
def t2m_modules() -> dict[str, torch.nn.Module]:
    """The modules the t2m evaluator file was written from, rebuilt from the seed."""
    return random_modules("t2m", seed=0)


@pytest.fixture(scope="module")
def t2m(root: Path) -> T2MEvaluator:
    return load_evaluator(evaluator_files(root, feature_dim=263))


@pytest.fixture(scope="module")
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    """N evaluator-normalised motions of T frames, zero-padded; lengths 4..64 including both ends."""
    gen = torch.Generator().manual_seed(1)
    lengths = torch.tensor([4, 64, 8, 36, 20, 64, 12, 44, 28, 60, 16, 52])
    motions = torch.randn(N, T, 263, generator=gen)
    motions *= (torch.arange(T)[None, :] < lengths[:, None])[..., None]
    return motions, lengths


def reference_embed(
    modules: dict[str, torch.nn.Module], motions: torch.Tensor, lengths: torch.Tensor
) -> torch.Tensor:
    """The specification's forward, as the literature's wrapper runs it: sort by length, drop the
    foot contacts, conv encoder on every frame, nn.GRU on the sorted packed sequence; unsorted here."""
    movement, motion = modules["movement_encoder"].eval(), modules["motion_encoder"].eval()
    order = torch.argsort(lengths, descending=True)
    with torch.no_grad():
        tokens = movement(motions[order][..., :-4])
        steps = lengths[order] // 4
        packed = pack_padded_sequence(motion.input_emb(tokens), steps, batch_first=True)
        _, h_n = motion.gru(packed, motion.hidden.repeat(1, len(order), 1))
        out = motion.output_net(torch.cat([h_n[0], h_n[1]], dim=-1))
    return out[torch.argsort(order)]


def small_checkpoint(dataset: str = "t2m") -> dict:
    """A structurally valid evaluator dict whose tensors are expanded zeros (tiny on disk)."""
    return {
        key: {name: torch.zeros(()).expand(shape) for name, shape in shapes.items()}
        for key, shapes in expected_shapes(dataset).items()
    } | {"epoch": 3, "iter": 7}


def files_for(tmp_path: Path, checkpoint: object, root: Path, name: str = "finest.tar") -> EvaluatorFiles:
    """EvaluatorFiles for `checkpoint` saved under tmp_path, with the t2m meta stats of `root`."""
    torch.save(checkpoint, tmp_path / name)
    meta = root / "t2m" / META_DIR
    return EvaluatorFiles(tmp_path / name, meta / "mean.npy", meta / "std.npy", None)


def load_error(files: EvaluatorFiles, **kwargs) -> str:
    with pytest.raises(EvaluatorError) as info:
        load_evaluator(files, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


# --------------------------------------------------------------------------- the file format and loading
def test_random_evaluator_has_the_real_file_format(root: Path):
    path = root / "t2m" / CHECKPOINT_FILE
    assert zipfile.is_zipfile(path) and not zipfile.is_zipfile(root / "kit" / CHECKPOINT_FILE)
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    assert set(checkpoint) == {
        "text_encoder",
        "motion_encoder",
        "movement_encoder",
        "opt_text_encoder",
        "opt_motion_encoder",
        "epoch",
        "iter",
    }
    assert isinstance(checkpoint["epoch"], int) and isinstance(checkpoint["iter"], int)
    counts = {
        key: sum(t.numel() for t in checkpoint[key].values())
        for key in ("movement_encoder", "motion_encoder")
    }
    assert counts == {"movement_encoder": 1_842_688, "motion_encoder": 15_747_584}
    assert sum(t.numel() for t in checkpoint["text_encoder"].values()) == 4_100_288
    assert checkpoint["text_encoder"]["pos_emb.weight"].shape == (300, 15)
    assert checkpoint["motion_encoder"]["hidden"].shape == (2, 1, 1024)
    for key in ("opt_text_encoder", "opt_motion_encoder"):
        assert checkpoint[key]["state"] == {} and len(checkpoint[key]["param_groups"]) == 1
    mean, std = np.load(root / "t2m" / META_DIR / "mean.npy"), np.load(root / "t2m" / META_DIR / "std.npy")
    assert mean.shape == std.shape == (263,)
    for sl in SMPL22_LAYOUT.groups().values():  # one std per feature group, as the dataset's Std
        assert np.all(std[sl] == std[sl.start])
    for sl in (SMPL22_LAYOUT.root, SMPL22_LAYOUT.contacts):  # 0.3 .. 1.5, divided by 25
        assert np.all(std[sl] <= 1.5 / 25)
    assert np.all(std[SMPL22_LAYOUT.ric] >= 0.3)


def test_zip_checkpoint_loads_strictly_and_is_detected_as_t2m(root: Path, t2m: T2MEvaluator, t2m_modules):
    assert (t2m.dataset, t2m.dim_pose) == ("t2m", 263)
    for key in ("movement_encoder", "motion_encoder"):
        loaded, reference = getattr(t2m, key).state_dict(), t2m_modules[key].state_dict()
        assert loaded.keys() == reference.keys()
        assert all(torch.equal(loaded[name], reference[name]) for name in reference)
    meta = root / "t2m" / META_DIR
    assert torch.equal(t2m.mean, torch.from_numpy(np.load(meta / "mean.npy")))
    assert torch.equal(t2m.std, torch.from_numpy(np.load(meta / "std.npy")))


def test_legacy_checkpoint_loads_and_is_detected_as_kit(root: Path):
    # no dataset, no dir: the meta is found beside the weights, which decide the dataset
    files = evaluator_files(checkpoint=root / "kit" / CHECKPOINT_FILE)
    assert files.dataset is None and files.mean == (root / "kit" / META_DIR / "mean.npy").resolve()
    kit = load_evaluator(files)
    assert (kit.dataset, kit.dim_pose) == ("kit", 251)
    assert kit.movement_encoder.main[0].weight.shape == (512, 247, 4)
    assert sum(p.numel() for p in kit.movement_encoder.parameters()) == 1_818_112
    rng_state = torch.get_rng_state()
    reference = random_modules("kit", seed=1)["motion_encoder"].state_dict()
    assert torch.equal(torch.get_rng_state(), rng_state)  # the seed does not touch the global RNG
    assert all(torch.equal(kit.motion_encoder.state_dict()[k], v) for k, v in reference.items())
    assert np.array_equal(kit.mean.numpy(), KIT_MEAN)  # the meta derived from the dataset stats
    std = kit.std.numpy()
    assert np.allclose(std[KIT21_LAYOUT.root], 2 / 25) and np.allclose(std[KIT21_LAYOUT.contacts], 2 / 25)
    assert np.allclose(std[KIT21_LAYOUT.ric], 2.0) and np.allclose(std[KIT21_LAYOUT.velocity], 2.0)
    motions = torch.randn(2, 16, 251)
    assert kit.embed(motions, torch.tensor([16, 8])).shape == (2, 512)


def test_evaluator_files_follow_the_checkpoints_folder_layout(root: Path):
    t2m, kit = evaluator_files(root, feature_dim=263), evaluator_files(root, feature_dim=251)
    assert t2m.checkpoint == root / "t2m" / "text_mot_match" / "model" / "finest.tar"
    assert t2m.std == root / "t2m" / "Comp_v6_KLD005" / "meta" / "std.npy"
    assert (t2m.dataset, kit.dataset) == ("t2m", "kit")
    assert kit.mean == root / "kit" / "Comp_v6_KLD005" / "meta" / "mean.npy"
    explicit = evaluator_files(root, std_path=kit.std, dataset="t2m")
    assert explicit.std == kit.std and explicit.mean == t2m.mean
    with pytest.raises(EvaluatorError, match=r"both exist: set evaluator.dataset"):
        evaluator_files(root)
    with pytest.raises(EvaluatorError, match="feature_dim 100 has no T2M evaluator"):
        evaluator_files(root, feature_dim=100)
    with pytest.raises(
        EvaluatorError, match=r"evaluator.dataset=kit expects 251-dim features, but the motions have 263"
    ):
        evaluator_files(root, dataset="kit", feature_dim=263)
    with pytest.raises(EvaluatorError, match=r"evaluator.dataset='humanml'"):
        evaluator_files(root, dataset="humanml")
    with pytest.raises(EvaluatorError, match=r"set evaluator.dir"):
        evaluator_files()


def test_missing_files_name_the_path_expected(root: Path, tmp_path: Path):
    with pytest.raises(
        EvaluatorError, match=r"evaluator.dir: the weights not found: expected the file .*t2m/text_mot"
    ):
        evaluator_files(tmp_path, dataset="t2m")
    with pytest.raises(
        EvaluatorError, match=f"evaluator.mean_path: .*expected the file {tmp_path / 'no.npy'}"
    ):
        evaluator_files(root, dataset="t2m", mean_path=tmp_path / "no.npy")
    lone = tmp_path / "finest.tar"
    lone.write_bytes(b"")
    with pytest.raises(EvaluatorError, match=r"evaluator.mean_path: .*Comp_v6_KLD005/meta/mean.npy"):
        evaluator_files(checkpoint=lone)


def test_the_one_dataset_folder_present_is_picked(tmp_path: Path):
    (tmp_path / "kit" / CHECKPOINT_FILE).parent.mkdir(parents=True)
    (tmp_path / "kit" / CHECKPOINT_FILE).write_bytes(b"")
    (tmp_path / "kit" / META_DIR).mkdir(parents=True)
    for name in ("mean.npy", "std.npy"):
        np.save(tmp_path / "kit" / META_DIR / name, np.ones(251, np.float32))
    files = evaluator_files(tmp_path)
    assert files.dataset == "kit" and files.std == tmp_path / "kit" / META_DIR / "std.npy"


def test_asking_for_the_other_dataset_is_refused(root: Path):
    files = evaluator_files(root, dataset="t2m")
    files.dataset = "kit"
    message = load_error(files)
    assert "holds the t2m evaluator (263-dim features), but the kit one (251-dim) was asked for" in message


def test_wrong_input_dim_is_named_with_both_expected_shapes(root: Path, tmp_path: Path):
    checkpoint = small_checkpoint()
    checkpoint["movement_encoder"]["main.0.weight"] = torch.zeros(()).expand(512, 100, 4)
    message = load_error(files_for(tmp_path, checkpoint, root))
    assert (
        "movement_encoder.main.0.weight has shape (512, 100, 4), expected (512, 259, 4) (t2m) or (512, 247, 4) (kit)"
        in message
    )


def test_missing_unexpected_and_misshapen_keys_are_named(root: Path, tmp_path: Path):
    checkpoint = small_checkpoint()
    del checkpoint["motion_encoder"]["gru.weight_hh_l0"]
    checkpoint["motion_encoder"]["extra.weight"] = torch.zeros(2)
    checkpoint["motion_encoder"]["output_net.3.weight"] = torch.zeros(()).expand(256, 1024)
    message = load_error(files_for(tmp_path, checkpoint, root))
    assert "does not match the t2m T2M evaluator" in message
    assert "missing motion_encoder.gru.weight_hh_l0" in message
    assert "unexpected motion_encoder.extra.weight" in message
    assert "motion_encoder.output_net.3.weight has shape (256, 1024), expected (512, 1024)" in message


def test_a_file_that_is_not_an_evaluator_is_named(root: Path, tmp_path: Path):
    message = load_error(files_for(tmp_path, {"state_dict": {}}, root))
    assert "is not a T2M evaluator" in message and "movement_encoder and motion_encoder" in message
    checkpoint = small_checkpoint()
    checkpoint["motion_encoder"] = [1, 2]
    assert "motion_encoder is a list, expected a state_dict" in load_error(
        files_for(tmp_path, checkpoint, root)
    )
    truncated = tmp_path / "truncated.tar"
    truncated.write_bytes((root / "t2m" / CHECKPOINT_FILE).read_bytes()[:4096])
    message = load_error(EvaluatorFiles(truncated, tmp_path / "m.npy", tmp_path / "s.npy", None))
    assert f"evaluator checkpoint {truncated} cannot be read" in message


def test_pickled_objects_are_refused_unless_trusted(root: Path, tmp_path: Path):
    checkpoint = small_checkpoint() | {"opt_motion_encoder": NotAStateDict()}
    files = files_for(tmp_path, checkpoint, root)
    message = load_error(files)
    assert "needs arbitrary-code unpickling" in message and "NotAStateDict" in message
    assert "evaluator.trust_checkpoint=true" in message
    assert load_evaluator(files, trust_checkpoint=True).dataset == "t2m"

    module = files_for(tmp_path, MovementConvEncoder(259), root, name="module.tar")
    message = load_error(module)
    assert "needs arbitrary-code unpickling" in message and "MovementConvEncoder" in message
    assert "is not a T2M evaluator" in load_error(module, trust_checkpoint=True)


@pytest.mark.parametrize(
    ("which", "values", "expected"),
    [
        (
            "mean",
            np.zeros(262, np.float32),
            r"evaluator.mean_path: .* has shape \(262,\) .* expects \(263,\)",
        ),
        (
            "std",
            np.r_[np.ones(262), 0.0].astype(np.float32),
            r"evaluator.std_path: .* entries <= 0 at dims 262",
        ),
        (
            "std",
            np.r_[np.nan, np.ones(262)].astype(np.float32),
            r"evaluator.std_path: .* non-finite entries at dims 0",
        ),
        ("mean", np.zeros((263, 1), np.float32), r"evaluator.mean_path: .* has shape \(263, 1\)"),
    ],
)
def test_bad_meta_stats_are_named(root: Path, tmp_path: Path, which: str, values: np.ndarray, expected: str):
    files = files_for(tmp_path, small_checkpoint(), root)
    bad = tmp_path / f"{which}.npy"
    np.save(bad, values)
    setattr(files, which, bad)
    with pytest.raises(EvaluatorError, match=expected):
        load_evaluator(files)


def test_unreadable_meta_stats_are_named(root: Path, tmp_path: Path):
    files = files_for(tmp_path, small_checkpoint(), root)
    files.std = tmp_path / "std.npy"
    files.std.write_bytes(b"not an npy file")
    with pytest.raises(EvaluatorError, match=rf"evaluator.std_path: {files.std} cannot be read as .npy"):
        load_evaluator(files)


# --------------------------------------------------------------------------- embeddings
def test_embeddings_match_the_reference_forward_of_the_fixture_modules(t2m: T2MEvaluator, t2m_modules, batch):
    motions, lengths = batch
    out = t2m.embed(motions, lengths)
    assert out.shape == (N, 512) and out.dtype == torch.float32 and torch.isfinite(out).all()
    reference = reference_embed(t2m_modules, motions, lengths)
    torch.testing.assert_close(out, reference, atol=1e-5, rtol=0)
    assert out.std() > 0.1  # the embeddings are not degenerate


def test_embeddings_come_back_in_input_order(t2m: T2MEvaluator, batch):
    motions, lengths = batch
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(
        t2m.embed(motions[perm], lengths[perm]), t2m.embed(motions, lengths)[perm], atol=1e-5, rtol=0
    )


def test_one_motion_alone_equals_the_same_motion_in_a_batch(t2m: T2MEvaluator, batch):
    motions, lengths = batch
    batched = t2m.embed(motions, lengths)
    alone = torch.cat([t2m.embed(motions[i : i + 1], lengths[i : i + 1]) for i in range(N)])
    torch.testing.assert_close(alone, batched, atol=1e-5, rtol=0)
    torch.testing.assert_close(t2m.embed(motions, lengths, chunk_size=5), batched, atol=1e-5, rtol=0)


@pytest.mark.parametrize("chunk_size", [256, 4])  # one chunk; three, each cropped to its own longest
def test_foot_contacts_and_frames_from_length_plus_3_are_not_read(t2m: T2MEvaluator, batch, chunk_size: int):
    motions, lengths = batch
    base = t2m.embed(motions, lengths, chunk_size=chunk_size)
    noisy = motions.clone()
    noisy[..., -4:] = 5 * torch.randn(N, T, 4)
    for i, m in enumerate(lengths.tolist()):
        noisy[i, m + 3 :] = 5 * torch.randn(max(T - m - 3, 0), 263)
    assert torch.equal(t2m.embed(noisy, lengths, chunk_size=chunk_size), base)


@pytest.mark.parametrize("chunk_size", [256, 4])  # one chunk; three, each cropped to its own longest
@pytest.mark.parametrize("offset", [0, 2])
def test_frames_length_and_length_plus_2_are_read(t2m: T2MEvaluator, batch, offset: int, chunk_size: int):
    motions, lengths = batch
    base = t2m.embed(motions, lengths, chunk_size=chunk_size)
    i = 7  # length 44 of T = 66, the longest of the second chunk of 4
    changed = motions.clone()
    changed[i, int(lengths[i]) + offset] = torch.randn(263)
    out = t2m.embed(changed, lengths, chunk_size=chunk_size)
    assert (out[i] - base[i]).norm() > 1e-3
    keep = torch.arange(N) != i
    assert torch.equal(out[keep], base[keep])


def test_folded_gru_equals_nn_gru_on_the_encoder_weights(t2m: T2MEvaluator):
    encoder = t2m.motion_encoder
    tokens = torch.randn(6, 49, 512)
    steps = torch.tensor([49, 10, 31, 49, 17, 40])
    with torch.inference_mode():
        plain = encoder.final_states(encoder.gru, encoder.input_emb(tokens), steps, enforce_sorted=False)
        folded = encoder.final_states(fold_input_embedding(encoder), tokens, steps, enforce_sorted=False)
    torch.testing.assert_close(folded, plain, atol=1e-5, rtol=0)
    assert plain.abs().mean() > 0.05


def test_embed_follows_weights_changed_after_loading(t2m: T2MEvaluator, batch):
    motions, lengths = batch
    evaluator = T2MEvaluator("t2m", t2m.mean, t2m.std)
    evaluator.load_state_dict(t2m.state_dict())
    first = evaluator.embed(motions[:3], lengths[:3])
    with torch.no_grad():
        evaluator.motion_encoder.gru.weight_hh_l0.mul_(0.5)
        evaluator.motion_encoder.input_emb.bias.add_(0.1)
    second = evaluator.embed(motions[:3], lengths[:3])
    modules = {"movement_encoder": evaluator.movement_encoder, "motion_encoder": evaluator.motion_encoder}
    assert (second - first).abs().max() > 1e-3
    torch.testing.assert_close(second, reference_embed(modules, motions[:3], lengths[:3]), atol=1e-5, rtol=0)


def test_evaluator_stays_in_eval_mode(t2m: T2MEvaluator):
    t2m.train()
    assert not any(m.training for m in t2m.modules())
    assert not any(p.requires_grad for p in t2m.parameters())


@pytest.mark.parametrize(
    ("motions", "lengths", "expected"),
    [
        (
            torch.zeros(2, 16, 263),
            torch.tensor([16, 6]),
            r"lengths\[1\] = 6 \(1 bad in all\): expected a multiple of 4 in \[4, 16\]",
        ),
        (torch.zeros(2, 16, 263), torch.tensor([0, 16]), r"lengths\[0\] = 0"),
        (torch.zeros(2, 16, 263), torch.tensor([20, 16]), r"lengths\[0\] = 20 .* in \[4, 16\]"),
        (torch.zeros(2, 16, 263), torch.tensor([16.0, 8.0]), r"expected \(2,\) integers"),
        (torch.zeros(2, 16, 263), torch.tensor([16]), r"lengths have shape \(1,\)"),
        (
            torch.zeros(2, 16, 251),
            torch.tensor([16, 8]),
            r"motions have shape \(2, 16, 251\); the t2m evaluator expects \(B, T, 263\)",
        ),
        (torch.zeros(16, 263), torch.tensor([16]), r"motions have shape \(16, 263\)"),
    ],
)
def test_bad_embed_input_is_named(t2m: T2MEvaluator, motions, lengths, expected: str):
    with pytest.raises(EvaluatorError, match=expected):
        t2m.embed(motions, lengths)


def test_non_finite_motions_are_named_by_row(t2m: T2MEvaluator):
    motions = torch.zeros(3, 8, 263)
    motions[2, 1, 7] = float("nan")
    with pytest.raises(EvaluatorError, match=r"motions at rows 2 give non-finite embeddings"):
        t2m.embed(motions, torch.tensor([8, 8, 8]))


def test_normalize_uses_the_evaluators_own_stats(t2m: T2MEvaluator, root: Path):
    meta = root / "t2m" / META_DIR
    mean, std = np.load(meta / "mean.npy"), np.load(meta / "std.npy")
    raw = torch.randn(2, 5, 263)
    expected = (raw.numpy() - mean) / std
    np.testing.assert_allclose(t2m.normalize(raw).numpy(), expected, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(t2m.denormalize(t2m.normalize(raw)), raw, atol=1e-5, rtol=1e-5)
    with pytest.raises(EvaluatorError, match=r"raw features have shape \(2, 251\)"):
        t2m.normalize(torch.zeros(2, 251))


# --------------------------------------------------------------------------- the stats check
@pytest.mark.parametrize("dim", [263, 251])
def test_std_ratios_tell_the_evaluator_meta_from_the_dataset_std(dim: int):
    data_std = np.random.default_rng(0).uniform(0.2, 2.0, dim).astype(np.float32)
    meta_std = evaluator_meta_std(data_std)
    assert std_ratios(meta_std, data_std) == pytest.approx({"root": 1 / 25, "ric": 1.0, "contacts": 1 / 25})
    assert meta_std_warning(meta_std, data_std) is None
    warning = meta_std_warning(data_std, data_std)
    assert warning is not None and "evaluator.std_path" in warning and "(ratio 1;" in warning
