"""The dataset builders: procedural motion (data=synthetic), the DeepMimic clips (data=demo),
and the cached HumanML3D-layout writing they share.

pybullet is a declared dependency: without it the demo tests fail (ImportError), never skip.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from datamodules import MotionDataModule, demo, synthetic
from datamodules import cache as builders
from datamodules.builders import build
from datamodules.cache import expected_manifest, is_complete, read_manifest
from datamodules.deepmimic import clip_joints, clip_paths, heading_angle, load_clips, parse_clip, resample
from datamodules.demo import build_demo_dataset, window_bounds
from datamodules.stats import compute_mean_std
from datamodules.synthetic import KINDS, build_synthetic_dataset, generate_motion, generate_motions
from motion_rvq.features import (
    SMPL22_LAYOUT,
    SMPL22_SKELETON,
    joints_to_features,
    mirror_joints,
    normalize_motion_positions,
    recover_joints,
)
from motion_rvq.features.skeleton import bone_lengths

ATOL = 1e-4
NUM_CLIPS = 20  # 15 humanoid3d clips + 5 walker variants
L_HIP, R_HIP, L_ANKLE, R_ANKLE, L_FOOT, R_FOOT, HEAD = 1, 2, 7, 8, 10, 11, 15
L_WRIST, R_WRIST = 20, 21
FLOOR_JOINTS = [L_ANKLE, R_ANKLE, L_FOOT, R_FOOT]


@pytest.fixture(scope="module")
def clips() -> dict[str, demo.Clip]:
    return load_clips()


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_demo_dataset(tmp_path_factory.mktemp("demo") / "demo")


def _round_trip_error(joints: np.ndarray) -> float:
    recovered = recover_joints(joints_to_features(joints))
    return float(np.abs(recovered - normalize_motion_positions(joints)[:-1]).max())


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob("*")) if p.is_file()}


def _names(data_dir: Path, split: str) -> list[str]:
    return (data_dir / f"{split}.txt").read_text().split()


def _root_speed(joints: np.ndarray) -> float:
    """Mean horizontal root speed in m/s of (T, 22, 3) joints at 20 fps."""
    return float(np.linalg.norm(np.diff(joints[:, 0, [0, 2]], axis=0), axis=-1).mean() * 20)


# ----------------------------------------------------------------------------- features round trip


def test_every_deepmimic_clip_recovers_its_normalised_joints_from_features(clips):
    assert len(clips) == NUM_CLIPS, sorted(clips)
    errors = {name: _round_trip_error(clip_joints(clip)) for name, clip in clips.items()}
    bad = {name: e for name, e in errors.items() if not e < ATOL}
    assert not bad, f"round trip error above {ATOL}: {bad}"


@pytest.mark.parametrize("kind", KINDS)
def test_every_synthetic_kind_recovers_its_normalised_joints_from_features(kind):
    for seed in range(3):
        joints = generate_motion(kind, np.random.default_rng(seed), 160)
        assert joints.shape == (160, 22, 3)
        assert _round_trip_error(joints) < ATOL, (kind, seed)


def test_mirrored_motion_features_recover_the_mirrored_joints(clips):
    motions = [clip_joints(clip) for clip in clips.values()]
    motions += [generate_motion(kind, np.random.default_rng(1), 90) for kind in KINDS]
    for joints in motions:
        mirrored = mirror_joints(joints)
        recovered = recover_joints(joints_to_features(mirrored))
        np.testing.assert_allclose(recovered, normalize_motion_positions(mirrored)[:-1], atol=ATOL)
        assert not np.allclose(recovered, recover_joints(joints_to_features(joints)), atol=1e-2)


# ----------------------------------------------------------------------------- DeepMimic parsing and resampling


def _tiny_clip_text(loop: str = "none") -> str:
    """Three keyframes 0.1 s then 0.05 s apart: root x 0 -> 1 -> 3, chest turning 0 -> 90 -> 90 degrees about z."""
    frames = []
    for duration, x, angle in ((0.1, 0.0, 0.0), (0.05, 1.0, np.pi / 2), (0.0, 3.0, np.pi / 2)):
        frame = [0.0] * 44
        frame[0], frame[1], frame[2] = duration, x, 0.9
        frame[4] = 1.0
        for start in (8, 12, 16, 21, 25, 30, 35, 39):
            frame[start] = 1.0
        frame[8:12] = [np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]
        frames.append(frame)
    return json.dumps({"Loop": loop, "Frames": frames})


def test_resampling_to_20_fps_interpolates_between_keyframes_by_their_durations():
    pose = resample(parse_clip("tiny", _tiny_clip_text()))
    # 0.15 s of keyframes -> samples at 0, 0.05, 0.10, 0.15
    np.testing.assert_allclose(pose.root_position[:, 0], [0.0, 0.5, 1.0, 3.0], atol=1e-12)
    angle = 2 * np.arctan2(pose.rotations["chest"][1, 3], pose.rotations["chest"][1, 0])
    assert angle == pytest.approx(np.pi / 4)  # slerp halfway between 0 and 90 degrees


def test_resampled_frame_count_follows_the_keyframe_durations(clips):
    for name, path in clip_paths().items():
        durations = np.asarray(json.loads(path.read_text())["Frames"])[:-1, 0]  # the last one ends the clip
        expected = int(np.floor(durations.sum() * 20 + 1e-6)) + 1
        assert len(clip_joints(clips[name])) == expected, name
    walk = clips["walk"]
    cycles = int(np.ceil(10.0 / walk.duration))
    assert (
        len(resample(walk, tile_seconds=10.0).root_position)
        == int(np.floor(cycles * walk.duration * 20 + 1e-6)) + 1
    )
    assert len(resample(clips["kick"], tile_seconds=10.0).root_position) == len(clip_joints(clips["kick"]))


def test_tiled_cycles_carry_the_root_on_without_seam_jumps(clips):
    for name in ("walk", "walker_turn_left1", "walker_turn_right0", "spin", "cartwheel", "crawl"):
        clip = clips[name]
        one, tiled = clip_joints(clip), clip_joints(clip, tile_seconds=12.0)
        cycle_step = np.linalg.norm(np.diff(one, axis=0), axis=-1).max()
        tiled_step = np.linalg.norm(np.diff(tiled, axis=0), axis=-1).max()
        assert tiled_step < 1.1 * cycle_step, (
            f"{name}: a seam jumps {tiled_step:.3f} m, the clip {cycle_step:.3f} m"
        )
    for name in ("walker_turn_left0", "walker_turn_left1", "walker_turn_right0", "walker_turn_right1"):
        clip = clips[name]
        cycles = int(np.ceil(12.0 / clip.duration))
        keyframe_headings = np.unwrap(heading_angle(clip.root_rotation))
        turn = keyframe_headings[-1] - keyframe_headings[0]
        headings = np.unwrap(heading_angle(resample(clip, tile_seconds=12.0).root_rotation))
        # each cycle starts facing where the last one ended: the turns add up (up to the last 1/20 s)
        assert headings[-1] - headings[0] == pytest.approx(cycles * turn, abs=0.15), name
    for name in ("walk", "run", "walker_0walk_forward"):  # straight: tiles stay on the clip's line
        clip = clips[name]
        per_cycle = np.linalg.norm((clip.root_position[-1] - clip.root_position[0])[[0, 2]])
        tiled = resample(clip, tile_seconds=12.0).root_position
        cycles = int(np.ceil(12.0 / clip.duration))
        assert np.linalg.norm((tiled[-1] - tiled[0])[[0, 2]]) == pytest.approx(
            cycles * per_cycle, rel=0.03
        ), name


# ----------------------------------------------------------------------------- DeepMimic mapped skeleton


def test_deepmimic_mapped_skeleton_has_constant_plausible_bone_lengths(clips):
    for name, clip in clips.items():
        lengths = bone_lengths(clip_joints(clip), SMPL22_SKELETON)[:, 1:]  # (T, 21)
        assert np.ptp(lengths, axis=0).max() < 1e-9, name
        assert (lengths > 0.05).all() and (lengths < 0.45).all(), name
    lengths = bone_lengths(clip_joints(clips["walk"])[0], SMPL22_SKELETON)
    for joint, metres in {4: 0.42, 7: 0.41, 18: 0.27, 20: 0.26}.items():  # thigh, shin, upper arm, forearm
        assert lengths[joint] == pytest.approx(metres, abs=0.01), SMPL22_SKELETON.joint_names[joint]


def test_deepmimic_walk_has_human_heights_and_feet_on_the_floor(clips):
    for name in ("walk", "walker_0walk_forward", "walker_turn_left0"):
        joints = clip_joints(clips[name])
        assert 1.35 < np.median(joints[:, HEAD, 1]) < 1.48, name
        on_floor = normalize_motion_positions(joints)[:, FLOOR_JOINTS, 1].min(axis=1)
        assert np.median(on_floor) < 0.03, name  # some foot point touches down
    run = normalize_motion_positions(clip_joints(clips["run"], tile_seconds=4.0))
    assert 2.5 < _root_speed(run) < 4.5


def _chirality(joints: np.ndarray) -> float:
    """(forward x up) . (right hip - left hip), forward = where the root goes: > 0 for a real,
    right-handed body whose labels are right; < 0 for a mirrored one."""
    forward = joints[-1, 0] - joints[0, 0]
    forward[1] = 0
    across = np.cross(forward / np.linalg.norm(forward), [0.0, 1.0, 0.0])
    return float(((joints[:, R_HIP] - joints[:, L_HIP]) @ across).mean())


def test_deepmimic_left_and_right_are_not_swapped(clips):
    walk = normalize_motion_positions(clip_joints(clips["walk"]))
    assert walk[-1, 0, 2] - walk[0, 0, 2] > 1.0  # faces +Z and walks forward
    assert (walk[:, L_FOOT, 2] - walk[:, L_ANKLE, 2]).mean() > 0.05  # toes point forward
    assert (walk[:, L_HIP, 0] - walk[:, 0, 0]).mean() > 0.05  # SMPL: the left hip is on +X facing +Z
    assert _chirality(walk) > 0.1
    assert _chirality(normalize_motion_positions(mirror_joints(clip_joints(clips["walk"])))) > 0.1
    raw = clip_joints(clips["walk"])  # DeepMimic faces +X with its right side +Z
    assert (raw[:, R_HIP, 2] - raw[:, L_HIP, 2]).mean() > 0.1
    for name, side in (("walker_turn_left1", 1), ("walker_turn_right1", -1)):
        turn = normalize_motion_positions(clip_joints(clips[name], tile_seconds=4.0))
        assert side * (turn[-1, 0, 0] - turn[0, 0, 0]) > 0.3, (
            f"{name} should curve to the body's {side:+d} x side"
        )


# ----------------------------------------------------------------------------- synthetic kinds


def _kind_stats(kind: str, seeds: range) -> list[dict[str, float]]:
    stats = []
    for seed in seeds:
        joints = normalize_motion_positions(generate_motion(kind, np.random.default_rng(seed), 120))
        features = joints_to_features(joints)
        ric = features[:, SMPL22_LAYOUT.ric].reshape(-1, 21, 3)  # root-relative, facing +Z
        stats.append(
            {
                "speed": _root_speed(joints),
                "height_range": float(np.ptp(joints[:, 0, 1])),
                "turn_rate": abs(2 * features[:, 0].sum()) / (len(features) / 20),
                "wrist_over_head": float((joints[:, [L_WRIST, R_WRIST], 1] - joints[:, [HEAD], 1]).max()),
                "wrist_forward": float(ric[:, [L_WRIST - 1, R_WRIST - 1], 2].max()),
            }
        )
    return stats


def test_synthetic_kinds_are_distinguishable():
    s = {kind: _kind_stats(kind, range(6)) for kind in KINDS}

    def values(kind: str, key: str) -> np.ndarray:
        return np.array([m[key] for m in s[kind]])

    assert values("run", "speed").min() > values("walk", "speed").max()
    assert values("walk", "speed").min() > 0.7
    assert values("turn", "turn_rate").min() > 0.35 > values("walk", "turn_rate").max()
    others = np.concatenate([values(k, "height_range") for k in KINDS if k != "jump"])
    assert values("jump", "height_range").min() > 0.25 > others.max()
    assert values("wave", "wrist_over_head").min() > 0.1 > values("walk", "wrist_over_head").max()
    assert values("reach", "wrist_forward").min() > values("wave", "wrist_forward").max()
    assert values("reach", "wrist_forward").min() > values("walk", "wrist_forward").max()
    for kind in ("wave", "reach"):
        assert values(kind, "speed").max() < 0.2, kind  # standing


def test_synthetic_motions_are_seeded_prefix_stable_and_in_length_range():
    first = generate_motions(8, seed=3)
    again = generate_motions(4, seed=3)
    assert [m.name for m in again] == [m.name for m in first[:4]]
    for a, b in zip(again, first, strict=False):
        np.testing.assert_array_equal(a.joints, b.joints)
    assert {m.kind for m in first} >= set(KINDS)
    assert all(40 <= len(m.joints) <= 196 for m in first)
    other = generate_motions(4, seed=4)
    assert not np.array_equal(other[0].joints[:40], first[0].joints[:40])


# ----------------------------------------------------------------------------- the HumanML3D layout


def _assert_humanml3d_layout(data_dir: Path) -> dict[str, list[str]]:
    splits = {split: _names(data_dir, split) for split in ("train", "val", "test")}
    names = [n for split in splits.values() for n in split]
    assert len(names) == len(set(names)) and splits["train"] and splits["val"] and splits["test"]
    assert _names(data_dir, "all") == names
    assert _names(data_dir, "train_val") == splits["train"] + splits["val"]
    assert sorted(p.stem for p in (data_dir / "new_joint_vecs").glob("*.npy")) == sorted(names)
    train = []
    for name in names:
        features = np.load(data_dir / "new_joint_vecs" / f"{name}.npy")
        joints = np.load(data_dir / "new_joints" / f"{name}.npy")
        assert features.dtype == np.float32 and features.ndim == 2 and features.shape[1] == 263, name
        assert joints.dtype == np.float32 and joints.shape == (len(features), 22, 3), name
        np.testing.assert_allclose(recover_joints(features), joints, atol=ATOL)
        if name in splits["train"]:
            train.append(features)
    mean, std = compute_mean_std(train)
    np.testing.assert_array_equal(np.load(data_dir / "Mean.npy"), mean)
    np.testing.assert_array_equal(np.load(data_dir / "Std.npy"), std)
    manifest = read_manifest(data_dir)
    assert manifest["summary"]["motions"] == len(names)
    assert {"builder", "version", "params", "source_fingerprint", "code_fingerprint"} <= set(manifest)
    return splits


def test_demo_build_writes_the_humanml3d_layout_split_by_clip(demo_dir):
    splits = _assert_humanml3d_layout(demo_dir)
    manifest = read_manifest(demo_dir)
    assert manifest["builder"] == "demo" and manifest["version"] == demo.BUILDER_VERSION

    def clip_of(name: str) -> str:
        return name.removeprefix("M").rsplit("_", 1)[0]

    clips_by_split = {split: {clip_of(n) for n in names} for split, names in splits.items()}
    assert clips_by_split["val"] == set(demo.DEFAULT_VAL_CLIPS)
    assert clips_by_split["test"] == set(demo.DEFAULT_TEST_CLIPS)
    assert len(clips_by_split["train"]) == NUM_CLIPS - 4
    for split, names in splits.items():  # mirrored copies sit with their originals
        originals = [n for n in names if not n.startswith("M")]
        assert sorted(f"M{n}" for n in originals) == sorted(n for n in names if n.startswith("M")), split
    lengths = {n: len(np.load(demo_dir / "new_joint_vecs" / f"{n}.npy")) + 1 for n in _names(demo_dir, "all")}
    short = {n for n, t in lengths.items() if t < 40}
    assert {clip_of(n) for n in short} == {"kick"}  # kept whole; the datamodule's min_length decides
    assert max(lengths.values()) <= 196
    # what the README states: 130 motions (train 104 / val 16 / test 10) on disk; the only ones
    # under 40 frames are the kick and its mirror (30 feature frames), both in train, which the
    # loader's 40 <= T < 200 filter drops: training sees 102 motions, val and test all of theirs
    assert {split: len(names) for split, names in splits.items()} == {"train": 104, "val": 16, "test": 10}
    features = {n: t - 1 for n, t in lengths.items()}
    assert {n: features[n] for n in short} == {"kick_00": 30, "Mkick_00": 30}
    assert short <= set(splits["train"])
    assert min(t for n, t in features.items() if n not in short) >= 40 and max(features.values()) < 196
    dm = MotionDataModule(data_dir=demo_dir, batch_size=4)
    dm.setup("fit")
    assert sorted(dm.dataset("train").names) == sorted(set(splits["train"]) - short)
    assert sorted(dm.dataset("val").names) == sorted(splits["val"])


def test_synthetic_build_writes_the_humanml3d_layout_with_seeded_splits(tmp_path):
    data_dir = build_synthetic_dataset(tmp_path / "syn", num_motions=20, seed=5)
    splits = _assert_humanml3d_layout(data_dir)
    assert [len(splits[s]) for s in ("train", "val", "test")] == [16, 2, 2]
    again = build_synthetic_dataset(tmp_path / "syn2", num_motions=20, seed=5)
    assert _names(again, "val") == splits["val"]
    assert _names(build_synthetic_dataset(tmp_path / "syn3", num_motions=20, seed=6), "val") != splits["val"]


def test_window_bounds_cut_long_sequences_into_consecutive_windows_in_range():
    rng = np.random.default_rng(0)
    assert window_bounds(150, 40, 196, rng) == [(0, 150)]
    assert window_bounds(20, 40, 196, rng) == [(0, 20)]
    bounds = window_bounds(1000, 40, 196, rng)
    assert bounds[0][0] == 0 and all(a[1] == b[0] for a, b in itertools.pairwise(bounds))
    assert all(40 <= b - a <= 196 for a, b in bounds)
    assert 1000 - bounds[-1][1] < 40  # only a tail too short for a window is dropped


# ----------------------------------------------------------------------------- caching


@pytest.mark.parametrize(
    ("name", "kwargs"), [("synthetic", {"num_motions": 8}), ("demo", {"tile_seconds": 4.0})]
)
def test_second_build_is_a_no_op(tmp_path, name, kwargs):
    data_dir = build(name, tmp_path / name, **kwargs)
    before = _mtimes(data_dir)
    assert build(name, tmp_path / name, **kwargs) == data_dir
    assert _mtimes(data_dir) == before


def test_unknown_builder_name_is_refused_with_the_known_names(tmp_path):
    with pytest.raises(ValueError, match=r"known builders: \['demo', 'synthetic'\]"):
        build("humanml3d", tmp_path / "x")


def test_changed_builder_version_or_parameters_rebuild(tmp_path, monkeypatch):
    data_dir = build_synthetic_dataset(tmp_path / "syn", num_motions=8)
    stamp = (data_dir / "builder.json").stat().st_mtime_ns
    monkeypatch.setattr(synthetic, "BUILDER_VERSION", synthetic.BUILDER_VERSION + 1)
    build_synthetic_dataset(tmp_path / "syn", num_motions=8)
    assert read_manifest(data_dir)["version"] == synthetic.BUILDER_VERSION
    assert (data_dir / "builder.json").stat().st_mtime_ns != stamp
    build_synthetic_dataset(tmp_path / "syn", num_motions=10)
    assert read_manifest(data_dir)["params"]["num_motions"] == 10
    assert len(_names(data_dir, "all")) == 10


def _copy_clips(motions_dir: Path, names: tuple[str, ...]) -> None:
    for name, path in clip_paths().items():
        if name in names:
            target = motions_dir / path.relative_to(
                path.parents[1] if name.startswith("walker_") else path.parent
            )
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(path, target)


def test_changed_source_clips_rebuild_and_identical_copies_do_not(tmp_path):
    names = ("walk", "kick", "walker_turn_left0")
    kwargs = {"val_clips": ["kick"], "test_clips": ["walker_turn_left0"], "tile_seconds": 3.0}
    source = tmp_path / "motions"
    _copy_clips(source, names)
    data_dir = build_demo_dataset(tmp_path / "demo", motions_dir=source, **kwargs)
    assert {n.rsplit("_", 1)[0] for n in _names(data_dir, "train")} == {"walk", "Mwalk"}
    before = _mtimes(data_dir)

    copy = tmp_path / "copy"
    shutil.copytree(source, copy)
    build_demo_dataset(tmp_path / "demo", motions_dir=copy, **kwargs)
    assert _mtimes(data_dir) == before  # same names, sizes and contents: same fingerprint

    clip = json.loads((copy / "humanoid3d_walk.txt").read_text())
    for frame in clip["Frames"]:
        frame[2] += 0.05  # the whole walk 5 cm higher: new contents
    (copy / "humanoid3d_walk.txt").write_text(json.dumps(clip))
    old_fingerprint = read_manifest(data_dir)["source_fingerprint"]
    build_demo_dataset(tmp_path / "demo", motions_dir=copy, **kwargs)
    assert read_manifest(data_dir)["source_fingerprint"] != old_fingerprint
    assert _mtimes(data_dir) != before


def test_interrupted_build_leaves_no_directory_that_passes_as_complete(tmp_path, monkeypatch):
    data_dir = tmp_path / "syn"
    real_save = builders.save_npy_atomic
    calls = []

    def failing_save(path, array):
        calls.append(path)
        if len(calls) == 7:
            raise KeyboardInterrupt("simulated interruption")
        return real_save(path, array)

    monkeypatch.setattr(builders, "save_npy_atomic", failing_save)
    with pytest.raises(KeyboardInterrupt):
        build_synthetic_dataset(data_dir, num_motions=8)
    assert not data_dir.exists()
    assert [p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")] == []

    monkeypatch.setattr(builders, "save_npy_atomic", real_save)
    build_synthetic_dataset(data_dir, num_motions=8)
    manifest = read_manifest(data_dir)
    before = _mtimes(data_dir)
    calls.clear()
    monkeypatch.setattr(builders, "save_npy_atomic", failing_save)
    with pytest.raises(KeyboardInterrupt):  # a rebuild with other parameters, interrupted
        build_synthetic_dataset(data_dir, num_motions=9)
    assert _mtimes(data_dir) == before and read_manifest(data_dir) == manifest  # the old build, intact
    expected = expected_manifest("synthetic", synthetic.BUILDER_VERSION, {**manifest["params"], "num_motions": 9},
                                 "procedural", [synthetic.__file__])  # fmt: skip
    assert not is_complete(data_dir, expected)
    assert is_complete(data_dir, manifest)


def test_leftovers_of_a_killed_build_are_never_used_and_get_removed(tmp_path):
    data_dir = build_synthetic_dataset(tmp_path / "syn", num_motions=8)
    stale = tmp_path / ".syn.tmp-killed00"  # named as tempfile.mkdtemp names it
    shutil.copytree(data_dir, stale)  # looks complete, but is nobody's data_dir
    shutil.rmtree(data_dir)
    build_synthetic_dataset(tmp_path / "syn", num_motions=8)
    assert not stale.exists() and is_complete(data_dir, read_manifest(data_dir))
    partial = tmp_path / "partial"
    (partial / "new_joint_vecs").mkdir(parents=True)  # no manifest: a half-written or foreign directory
    np.save(partial / "new_joint_vecs" / "000000.npy", np.zeros((50, 263), np.float32))
    with pytest.raises(FileExistsError, match="not written by a dataset builder"):
        build_synthetic_dataset(partial, num_motions=8)
    assert (partial / "new_joint_vecs" / "000000.npy").exists()


def _build_in_child(data_dir: str, log: str) -> None:
    real_write = builders.write_motion_set

    def logged_write(out_dir, motions):
        with open(log, "a") as f:
            f.write(f"{os.getpid()}\n")
        return real_write(out_dir, motions)

    builders.write_motion_set = logged_write
    build_synthetic_dataset(data_dir, num_motions=16, seed=1)


def test_concurrent_builders_wait_for_one_another_and_build_once(tmp_path):
    context = multiprocessing.get_context("fork")
    log = tmp_path / "builds.log"
    processes = [
        context.Process(target=_build_in_child, args=(str(tmp_path / "syn"), str(log))) for _ in range(3)
    ]
    for p in processes:
        p.start()
    for p in processes:
        p.join(timeout=120)
    assert [p.exitcode for p in processes] == [0, 0, 0]
    assert len(log.read_text().split()) == 1  # one built, the others found it done
    _assert_humanml3d_layout(tmp_path / "syn")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".syn.lock", "builds.log", "syn"]
