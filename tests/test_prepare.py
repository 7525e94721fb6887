"""`motion-rvq-prepare`: BVH files and joint arrays to a HumanML3D-layout dataset, run as a user runs it.

The round trip: joints of demo clips (SMPL-22, metres) at 30 and 120 fps are written as BVH
files of a 22-joint rig (rotations solved per frame, several rotation orders, metres and
centimetres, Y up and Z up); the command must give back the same joints, resampled to 20 fps
(computed here with np.interp), to 1e-5 m, and the features `joints_to_features` gives on them.
The joints at 30 and 120 fps come from the clips' keyframes at that rate (the demo's own
resampler): joints interpolated linearly from 20 fps would not be those of a rigid skeleton
(their bones shrink between frames) and no BVH rig could reproduce them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from datamodules.bvh import rotations_to_euler, write_bvh
from datamodules.deepmimic import clip_joints, deepmimic_kinematics, load_clips, resample, to_smpl22
from datamodules.prepare import cut_pieces
from datamodules.prepare_splits import source_name, split_counts
from motion_rvq.features import SMPL22_SKELETON, joints_to_features, normalize_motion_positions

NAMES = list(SMPL22_SKELETON.joint_names)
PARENTS = np.array(SMPL22_SKELETON.parents)
CHILDREN = [[c for c in range(len(NAMES)) if PARENTS[c] == j] for j in range(len(NAMES))]
ORDERS = ("ZXY", "XYZ", "ZYX", "YXZ", "XZY", "YZX")
TOL = 1e-5


# ----------------------------------------------------------------------------- a BVH writer for joints


def _frames(vectors: np.ndarray) -> np.ndarray:
    """Orthonormal frames (..., 3, 3) whose first column is along `vectors` (..., 3)."""
    x = vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)
    helper = np.eye(3)[np.abs(x).argmin(axis=-1)]
    y = helper - (helper * x).sum(-1, keepdims=True) * x
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def _kabsch(rest: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotations (T, 3, 3) taking the rest vectors (k, 3) onto the current ones (T, k, 3)."""
    h = np.einsum("ki,tkj->tij", rest, current)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    fix = np.eye(3) * np.ones((len(d), 1, 1))
    fix[:, 2, 2] = d
    return np.swapaxes(vt, -1, -2) @ fix @ np.swapaxes(u, -1, -2)


def write_joints_bvh(path, joints, fps, *, scale=1.0, z_up=False, shift=0, seed=0, names=NAMES):
    """Joints (T, 22, 3) of a rigid skeleton, metres, Y up, as a BVH file of a 22-joint rig.

    The rest offsets are frame 0's bones turned by a random rotation per joint (so no rotation
    is trivial); each joint's global rotation is solved per frame from its children's rest
    offsets and current bones (Kabsch for several children, a minimal-frame rotation for one),
    local = parent^T global, written in the orders ORDERS[(j + shift) % 6]."""
    p = np.asarray(joints, dtype=np.float64)
    if z_up:
        p = np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)
    p = p * scale
    rng = np.random.default_rng(seed)
    turn = _kabsch(np.eye(3), rng.normal(size=(len(NAMES), 3, 3)))  # random rotations
    offsets = np.zeros((len(NAMES), 3))
    for c in range(1, len(NAMES)):
        offsets[c] = turn[PARENTS[c]].T @ (p[0, c] - p[0, PARENTS[c]])
    rotations = np.zeros((len(p), len(NAMES), 3, 3))
    for j in range(len(NAMES)):
        kids = CHILDREN[j]
        if not kids:
            rotations[:, j] = rotations[:, PARENTS[j]]
            continue
        bones = p[:, kids] - p[:, j : j + 1]
        if len(kids) == 1:
            rotations[:, j] = _frames(bones[:, 0]) @ np.swapaxes(_frames(offsets[kids[0]]), -1, -2)
        else:
            rotations[:, j] = _kabsch(offsets[kids], bones)
    local = rotations.copy()
    local[:, 1:] = np.swapaxes(rotations[:, PARENTS[1:]], -1, -2) @ rotations[:, 1:]
    orders = [ORDERS[(j + shift) % len(ORDERS)] for j in range(len(NAMES))]
    euler = np.stack([rotations_to_euler(local[:, j], orders[j]) for j in range(len(NAMES))], axis=1)
    write_bvh(path, names, PARENTS, offsets, euler, orders, p[:, 0], fps)


def resample_linear(joints: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """np.interp of every coordinate at t = i / fps_out within the duration."""
    t_in = np.arange(len(joints)) / fps_in
    t_out = np.arange(int(np.floor((len(joints) - 1) * fps_out / fps_in + 1e-9)) + 1) / fps_out
    flat = joints.reshape(len(joints), -1)
    return np.stack([np.interp(t_out, t_in, flat[:, k]) for k in range(flat.shape[1])], -1).reshape(
        len(t_out), *joints.shape[1:]
    )


def clip_at(clip, tile_seconds: float, fps: float) -> np.ndarray:
    """A demo clip's SMPL-22 joints (T, 22, 3) at `fps` (a rigid skeleton at any rate)."""
    return to_smpl22(deepmimic_kinematics(resample(clip, tile_seconds, fps)))


@pytest.fixture(scope="module")
def clips():
    return load_clips()


def _run(commands, *args, check=True):
    return commands("motion-rvq-prepare", *map(str, args), check=check, timeout=300)


def _one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    return lines[0]


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- the round trip


ROUND_TRIP = {  # file -> (clip, tile seconds, fps, scale, z up, order shift)
    "walk_cm_yup_120.bvh": ("walk", 15.0, 120, 100.0, False, 0),
    "moves/dance_m_zup_30.bvh": ("dance_b", 0.0, 30, 1.0, True, 1),
    "moves/punch_cm_zup_30.bvh": ("punch", 0.0, 30, 100.0, True, 2),
    "spin_m_yup_120.bvh": ("spin", 0.0, 120, 1.0, False, 3),
}


def test_bvh_round_trip_gives_back_the_joints_and_their_features(commands, clips, tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    write_round_trip_files(src)
    expected = {
        rel: resample_linear(clip_at(clips[c], tile, fps), fps, 20)
        for rel, (c, tile, fps, *_) in ROUND_TRIP.items()
    }
    ran = _run(commands, src, out)
    assert f"next: motion-rvq-train data=humanml3d data.data_dir={out}" in ran.stdout
    index = json.loads((out / "index.json").read_text())
    files = {f["path"]: f for f in index["files"]}
    assert sorted(files) == sorted(ROUND_TRIP) and index["skipped"] == []
    checked = 0
    for rel, (_, _, fps, scale, z_up, _) in ROUND_TRIP.items():
        info = files[rel]
        assert (info["fps"], info["units"], info["up"]) == (
            fps,
            "cm" if scale == 100 else "m",
            "z" if z_up else "y",
        )
        assert info["resampling"] == ("every 6th frame" if fps == 120 else "linear interpolation")
        assert info["output_frames"] == len(expected[rel])
        cut = cut_pieces(len(expected[rel]), 196, 40, 0)
        assert [(p["start"], p["stop"]) for p in info["pieces"]] == cut.kept
        for piece in info["pieces"]:
            want = expected[rel][piece["start"] : piece["stop"]]
            got = np.load(out / "new_joints" / f"{piece['name']}.npy")
            np.testing.assert_allclose(got, normalize_motion_positions(want)[:-1], atol=TOL, rtol=0)
            features = np.load(out / "new_joint_vecs" / f"{piece['name']}.npy")
            np.testing.assert_allclose(features, joints_to_features(want), atol=TOL, rtol=0)
            checked += 1
    assert checked == 5  # the 15 s walk is cut in two
    assert [p["name"] for p in files["walk_cm_yup_120.bvh"]["pieces"]] == [
        "walk_cm_yup_120_000",
        "walk_cm_yup_120_001",
    ]
    assert files["moves/dance_m_zup_30.bvh"]["pieces"][0]["name"] == "moves_dance_m_zup_30"
    listed = sorted(n for s in ("train", "val", "test") for n in (out / f"{s}.txt").read_text().split())
    assert listed == sorted(p["name"] for f in index["files"] for p in f["pieces"])


# ----------------------------------------------------------------------------- maps and bad files


def test_a_map_missing_a_joint_names_it_and_the_rigs_joints(commands, clips, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    rig = [n.replace("left_collar", "LeftClavicle") for n in NAMES]
    write_joints_bvh(src / "take.bvh", clip_joints(clips["walk"]), 20, names=rig)
    ran = _run(commands, src, tmp_path / "out", "--joint-map", "smpl", check=False)
    line = _one_line(ran.stderr)
    assert ran.returncode == 1 and str(src / "take.bvh") in line and "SMPL joint 'left_collar'" in line
    assert all(name in line.partition("the rig's joints: ")[2] for name in rig), line
    auto = _one_line(_run(commands, src, tmp_path / "out", check=False).stderr)
    assert "no joint-map preset fits" in auto and "'left_collar'" in auto and "LeftClavicle" in auto
    (tmp_path / "map.yaml").write_text("left_collar: {between: [spine3, left_shoulder], at: 0.5}\n")
    partial = _one_line(
        _run(commands, src, tmp_path / "out", "--joint-map", tmp_path / "map.yaml", check=False).stderr
    )
    assert "SMPL joint 'pelvis'" in partial and "LeftClavicle" in partial
    full = "\n".join(f"{n}: {n}" for n in NAMES if n != "left_collar") + "\nleft_collar: LeftClavicle\n"
    (tmp_path / "map.yaml").write_text(full)
    _run(commands, src, tmp_path / "out", "--joint-map", tmp_path / "map.yaml", "--min-length", "20")
    (used,) = json.loads((tmp_path / "out" / "index.json").read_text())["joint_maps"].values()
    assert used["joints"]["left_collar"] == "LeftClavicle" and used["map"] == str(tmp_path / "map.yaml")


def test_a_malformed_bvh_stops_with_one_line_or_is_skipped(commands, clips, tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    for name in ("a", "b"):
        write_joints_bvh(src / f"{name}.bvh", clip_joints(clips["walk"], tile_seconds=3), 20)
    text = (src / "a.bvh").read_text().splitlines()
    text[-3] = text[-3] + " 1.0"  # a frame with one value too many
    (src / "bad.bvh").write_text("\n".join(text) + "\n")
    ran = _run(commands, src, out, check=False)
    line = _one_line(ran.stderr)
    assert ran.returncode == 1 and f"{src / 'bad.bvh'}:{len(text) - 2}:" in line, line
    assert not out.exists() and not list(tmp_path.glob(".out*"))  # nothing written
    ran = _run(commands, src, out, "--on-bad-file", "skip")
    index = json.loads((out / "index.json").read_text())
    assert [f["path"] for f in index["files"]] == ["a.bvh", "b.bvh"]
    assert [s["path"] for s in index["skipped"]] == ["bad.bvh"] and "line" in index["skipped"][0]["reason"]
    assert "bad.bvh" in ran.stdout and "1 skipped" in ran.stdout


def test_joint_arrays_npy_and_npz_with_names_fps_and_kit21(commands, clips, tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    walk = clip_joints(clips["walk"], tile_seconds=8)
    np.save(src / "plain.npy", walk)  # SMPL-22 order, metres, no fps: --source-fps
    order = np.random.default_rng(0).permutation(22)
    np.savez(src / "named.npz", positions=walk[:, order] * 1000, fps=40.0, names=np.array(NAMES)[order])
    as_bytes = np.array(NAMES, dtype="S")[order]  # the names as byte strings, as HDF5 exports give them
    np.savez(src / "bytes.npz", positions=walk[:, order] * 1000, fps=40.0, names=as_bytes)
    ran = _run(commands, src, out, check=False)
    assert ran.returncode == 1 and "plain.npy: no frame rate" in _one_line(ran.stderr)
    _run(commands, src, out, "--source-fps", 20)
    files = {f["path"]: f for f in json.loads((out / "index.json").read_text())["files"]}
    assert files["named.npz"]["units"] == "mm" and files["named.npz"]["resampling"] == "every 2nd frame"
    a, b = (np.load(out / "new_joint_vecs" / f"{n}.npy") for n in ("plain", "named"))
    np.testing.assert_allclose(b, joints_to_features(walk[::2][: len(b) + 1]), atol=TOL)
    np.testing.assert_allclose(a, joints_to_features(walk), atol=TOL)
    np.testing.assert_array_equal(np.load(out / "new_joint_vecs" / "bytes.npy"), b)
    kit = tmp_path / "kit"
    ran = _run(commands, src, kit, "--source-fps", 20, "--skeleton", "kit21", "--min-length", 20)
    assert "data=kit" in ran.stdout and json.loads((kit / "index.json").read_text())["fps"] == 12.5
    kit_joints = np.load(kit / "new_joints" / "plain.npy")
    assert np.load(kit / "new_joint_vecs" / "plain.npy").shape[1] == 251 and kit_joints.shape[1:] == (21, 3)
    assert 1000 < np.ptp(kit_joints[..., 1]) < 2000  # millimetres


# ----------------------------------------------------------------------------- caching and interruption


def test_preparing_twice_is_byte_identical(commands, clips, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_joints_bvh(src / "w.bvh", clip_at(clips["walk"], 6, 30), 30)
    np.save(src / "d.npy", clip_joints(clips["dance_b"], tile_seconds=4))
    args = ("--source-fps", 20, "--split", "0.5,0.5,0")
    _run(commands, src, tmp_path / "one", *args)
    first = _files(tmp_path / "one")
    again = _run(commands, src, tmp_path / "one", *args)
    assert "is up to date" in again.stdout and _files(tmp_path / "one") == first
    _run(commands, src, tmp_path / "two", *args)
    assert _files(tmp_path / "two") == first
    _run(commands, src, tmp_path / "one", *args[:2], "--split", "0.5,0,0.5")
    assert _files(tmp_path / "one") != first  # other options rebuild


def test_an_interrupted_prepare_leaves_no_partial_file_and_reruns(commands, tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    rng = np.random.default_rng(0)
    walk = clip_joints(load_clips()["walk"], tile_seconds=400)  # 8000 frames: 41 pieces
    for k in range(4):
        np.save(src / f"long{k}.npy", walk + rng.normal(scale=1e-3, size=walk.shape))
    proc = commands.popen(
        "motion-rvq-prepare", str(src), str(out), "--source-fps", "20", cwd=tmp_path / "cwd"
    )
    staged = None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        staged = next((p for p in tmp_path.glob(".out.tmp-*") if any(p.rglob("*.npy"))), None)
        if staged is not None:
            break
        time.sleep(0.002)
    assert staged is not None and proc.poll() is None, "the prepare ended before it could be interrupted"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()  # only the staging directory holds files
    _run(commands, src, out, "--source-fps", 20)
    assert not list(tmp_path.glob(".out.tmp-*")) and (out / "builder.json").is_file()
    index = json.loads((out / "index.json").read_text())
    assert index["summary"]["pieces"] == 4 * 41
    assert len(list((out / "new_joint_vecs").glob("*.npy"))) == 4 * 41


# ----------------------------------------------------------------------------- training on it


def test_a_prepared_directory_is_never_built_over_by_another_builder_or_with_added_files(
    commands, clips, tmp_path
):
    """The data configs that build their own data (data=demo, data=synthetic, as debug=smoke
    sets) pointed at a prepared dataset, and OUT as a file or a prepared dataset holding files
    the user added (a rebuild would replace it whole): each refused in one line, nothing changed.
    An OUT that is a symbolic link is built where it leads."""
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    write_joints_bvh(src / "w.bvh", clip_at(clips["walk"], 6, 30), 30)
    np.save(src / "d.npy", clip_joints(clips["dance_b"], tile_seconds=4))
    args = ("--source-fps", 20, "--split", "0.5,0.5,0")
    _run(commands, src, out, *args)
    (tmp_path / "afile").write_text("mine")
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    before = _files(tmp_path)
    ran = commands.together(
        ("motion-rvq-train", "debug=smoke", f"data.data_dir={out}", "trainer.max_steps=1"),
        ("motion-rvq-prepare", str(src), str(tmp_path / "afile"), *map(str, args)),
        ("motion-rvq-prepare", str(src), str(tmp_path / "link"), *map(str, args)),
        check=False,
    )
    expected = [
        f"{out} holds the prepare builder's data (its builder.json), not the synthetic builder's: it is left "
        "alone; to train on it, give data=humanml3d",
        f"{tmp_path / 'afile'} is a file: expected a directory",
    ]
    for proc, needle in zip(ran[:2], expected, strict=True):
        assert proc.returncode != 0 and needle in proc.stderr.strip().splitlines()[-1], proc.stderr[-1500:]
    assert ran[2].returncode == 0 and (tmp_path / "link").is_symlink()  # built where the link leads
    after = _files(tmp_path)
    assert {k.removeprefix("real/"): v for k, v in after.items() if k.startswith("real/")} == {
        k.removeprefix("out/"): v for k, v in before.items() if k.startswith("out/")
    }
    assert {k: v for k, v in after.items() if not k.startswith(("real/", ".real"))} == before
    (out / "texts").mkdir()
    (out / "texts" / "w.txt").write_text("a person walks#a/DET#0.0#0.0\n")
    before = _files(tmp_path)
    proc = _run(commands, src, out, "--source-fps", 20, "--split", "0.5,0,0.5", check=False)
    assert proc.returncode != 0 and "holds files its build did not write (texts)" in _one_line(proc.stderr)
    assert _files(tmp_path) == before


def test_files_that_cannot_be_read_or_named_are_bad_files_not_a_crash_or_a_hang(commands, clips, tmp_path):
    """A pipe and a dangling link (opened before any reading, a pipe would hang), a name that is
    not UTF-8 (a traceback), and names that a split file cannot hold (white space at an end, a
    newline): one line naming the file, or with --on-bad-file skip each left out with its reason.
    --fps inf is a bad option."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("a", "b"):
        np.save(src / f"{name}.npy", clip_joints(clips["walk"], tile_seconds=3))
    os.mkfifo(src / "pipe.bvh")
    (src / "gone.npy").symlink_to(tmp_path / "nowhere.npy")
    shutil.copy(src / "a.npy", os.fsencode(src) + b"/bad\xff.npy")
    shutil.copy(src / "a.npy", src / " lead.npy")
    shutil.copy(src / "a.npy", src / "two\nlines.npy")
    first = _run(commands, src, tmp_path / "out", "--source-fps", 20, check=False)
    assert first.returncode == 1 and not (tmp_path / "out").exists()
    assert "not a regular file" in _one_line(first.stderr) or "not valid UTF-8" in _one_line(first.stderr)
    ran = _run(
        commands, src, tmp_path / "out", "--source-fps", 20, "--on-bad-file", "skip", "--split", "1,1,0"
    )
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    reasons = {x["path"]: x["reason"] for x in index["skipped"]}
    assert reasons["pipe.bvh"].startswith("not a regular file") and reasons["gone.npy"].startswith(
        "not a regular"
    )
    assert reasons["bad\\xff.npy"] == "its name is not valid UTF-8"
    assert "not a usable name" in reasons[" lead.npy"] and "not a usable name" in reasons["two\nlines.npy"]
    assert sorted(
        n for s in ("train", "val") for n in (tmp_path / "out" / f"{s}.txt").read_text().split()
    ) == ["a", "b"]
    assert "files: 7 found, 2 prepared, 5 skipped" in ran.stdout
    bad = _run(commands, src, tmp_path / "o2", "--fps", "inf", check=False)
    assert bad.returncode != 0 and "--fps inf: expected a number > 0" in bad.stderr


def test_a_dataset_prepared_into_src_is_no_source_of_the_next(commands, clips, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("a", "b"):
        np.save(src / f"{name}.npy", clip_joints(clips["walk"], tile_seconds=3))
    _run(commands, src, src / "hml", "--source-fps", 20, "--quiet")
    _run(commands, src, src / "kit", "--source-fps", 20, "--skeleton", "kit21", "--quiet")
    index = json.loads((src / "kit" / "index.json").read_text())
    assert sorted(f["path"] for f in index["files"]) == ["a.npy", "b.npy"] and not index["skipped"]


def test_motion_rvq_train_trains_on_a_prepared_directory(commands, clips, tiny_training, tmp_path):
    src, out = tmp_path / "src", tmp_path / "out"
    src.mkdir()
    for name in ("walk", "run", "dance_a", "spin", "jump", "punch", "walker_turn_left0", "getup_faceup"):
        np.save(src / f"{name}.npy", clip_joints(clips[name], tile_seconds=5))
    _run(commands, src, out, "--source-fps", 20, "--split", "0.6,0.2,0.2")
    overrides = [o for o in tiny_training if not o.startswith("data=")]
    ran = commands(
        "motion-rvq-train", "data=humanml3d", f"data.data_dir={out}", "trainer.max_steps=2",
        "data.num_workers=0", *overrides,
    )  # fmt: skip
    assert list(ran.cwd.glob("outputs/*/*/checkpoints/last.ckpt"))


# ----------------------------------------------------------------------------- the pieces, names, splits


def test_pieces_names_and_split_counts():
    assert cut_pieces(197, 196, 40, 0).kept == [(0, 197)]
    cut = cut_pieces(500, 196, 40, 0)
    assert cut.kept == [(0, 197), (196, 393), (392, 500)] and cut.was_cut
    overlapped = cut_pieces(500, 196, 40, 20)
    assert overlapped.kept[1] == (176, 373)
    tail = cut_pieces(220, 196, 40, 0)
    assert tail.kept == [(0, 197)] and tail.dropped == 23
    assert cut_pieces(30, 196, 40, 0).kept == []
    assert source_name("walks/a.b.bvh") == "walks_a.b"
    assert split_counts(10, (0.8, 0.1, 0.1)) == [8, 1, 1]
    assert split_counts(3, (0.8, 0.1, 0.1)) == [1, 1, 1]
    assert split_counts(1, (0.8, 0.1, 0.1)) == [1, 0, 0]
    assert split_counts(7, (1, 0, 0)) == [7, 0, 0]


def test_split_lists_from_a_directory(commands, clips, tmp_path):
    src, lists = tmp_path / "src", tmp_path / "lists"
    (src / "sub").mkdir(parents=True)
    lists.mkdir()
    for name in ("a", "b", "sub/c"):
        np.save(src / f"{name}.npy", clip_joints(clips["spin"]))
    (lists / "train.txt").write_text("a\nsub/c.npy\n")
    (lists / "val.txt").write_text("b\n")
    _run(commands, src, tmp_path / "out", "--source-fps", 20, "--split-dir", lists)
    assert (tmp_path / "out" / "train.txt").read_text().split() == ["a", "sub_c"]
    assert (tmp_path / "out" / "val.txt").read_text().split() == ["b"]
    (lists / "test.txt").write_text("nosuch\n")
    line = _one_line(
        _run(commands, src, tmp_path / "out2", "--source-fps", 20, "--split-dir", lists, check=False).stderr
    )
    assert f"{lists / 'test.txt'}, line 1: 'nosuch' names no" in line
    (lists / "test.txt").write_text("")
    (lists / "val.txt").write_text("")
    line = _one_line(
        _run(commands, src, tmp_path / "out2", "--source-fps", 20, "--split-dir", lists, check=False).stderr
    )
    assert f"{src / 'b.npy'} is in none of {lists}/train.txt, val.txt, test.txt" in line
    assert not (tmp_path / "out2").exists()


def test_the_command_is_quiet_and_without_a_bar_off_a_terminal(commands, clips, tmp_path):
    (tmp_path / "src").mkdir()
    np.save(tmp_path / "src" / "a.npy", clip_joints(clips["spin"]))
    argv = commands.argv(
        "motion-rvq-prepare", tmp_path / "src", tmp_path / "out", "--source-fps", "20", "--quiet"
    )
    ran = subprocess.run(argv, capture_output=True, text=True, check=True)
    assert ran.stdout.splitlines() == [
        f"next: motion-rvq-train data=humanml3d data.data_dir={tmp_path / 'out'}"
    ]
    assert ran.stderr == ""


# ----------------------------------------------------------------------------- presets and units

LAFAN1 = ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightLeg", "RightFoot", "RightToe",
          "Spine", "Spine1", "Spine2", "Neck", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
          "RightShoulder", "RightArm", "RightForeArm", "RightHand"]  # fmt: skip
MIXAMO = [f"mixamorig:{n}" for n in LAFAN1 if "Toe" not in n] + [
    "mixamorig:LeftToeBase", "mixamorig:LeftToe_End", "mixamorig:RightToeBase", "mixamorig:HeadTop_End",
    "mixamorig:RightHandThumb1",
]  # fmt: skip
# A CMU-named rig in the CMU conversions' unit (1/0.45 inch), their proportions rounded: (name, parent, offset).
CMU_RIG = [
    ("Hips", -1, (0, 0, 0)), ("LHipJoint", 0, (0, 0, 0)), ("LeftUpLeg", 1, (1.9, -1.7, 0.8)),
    ("LeftLeg", 2, (2.4, -6.5, 0)), ("LeftFoot", 3, (2.5, -7.0, 0)), ("LeftToeBase", 4, (0.2, -0.4, 1.9)),
    ("RHipJoint", 0, (0, 0, 0)), ("RightUpLeg", 6, (-1.7, -1.7, 0.8)), ("RightLeg", 7, (-2.4, -6.7, 0)),
    ("RightFoot", 8, (-2.4, -6.7, 0)), ("RightToeBase", 9, (-0.2, -0.6, 2.0)), ("LowerBack", 0, (0, 0, 0)),
    ("Spine", 11, (0, 2.2, 0)), ("Spine1", 12, (0.1, 2.2, -0.2)), ("Neck", 13, (0, 0, 0)),
    ("Neck1", 14, (-0.1, 1.4, 0.3)), ("Head", 15, (0.2, 1.5, -0.3)), ("LeftShoulder", 13, (0, 0, 0)),
    ("LeftArm", 17, (3.3, 0.9, 0)), ("LeftForeArm", 18, (5.0, 0, 0)), ("LeftHand", 19, (3.4, 0, 0)),
    ("RightShoulder", 13, (0, 0, 0)), ("RightArm", 21, (-3.2, 1.0, 0.3)), ("RightForeArm", 22, (-5.2, 0, 0)),
    ("RightHand", 23, (-3.4, 0, 0)),
]  # fmt: skip


def test_auto_picks_the_preset_of_each_rig():
    from datamodules.joint_maps import auto_map, parse_joint_map

    smpl_export = ["Pelvis", *[n.replace("left_", "L_").replace("right_", "R_").title() for n in NAMES[1:]]]
    for rig, name, left_foot in [
        (LAFAN1, "lafan1", "LeftToe"), (MIXAMO, "mixamo", "mixamorig:LeftToeBase"),
        ([n for n, _, _ in CMU_RIG], "cmu", "LeftToeBase"), (smpl_export, "smpl", "L_Foot"),
    ]:  # fmt: skip
        resolved = auto_map(rig, "rig.bvh")
        assert resolved.name == name and resolved.to_json()["joints"]["left_foot"] == left_foot
    with pytest.raises(ValueError, match=r"map.yaml: 'hips' is not an SMPL-22 joint"):
        parse_joint_map("hips: Hips\n", "map.yaml")
    with pytest.raises(ValueError, match=r"map.yaml: neck: expected a rig joint name or \{between"):
        parse_joint_map("neck: {between: [A], at: 2}\n", "map.yaml")


def test_a_cmu_rig_is_read_in_its_own_unit(commands, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    frames = 100
    euler = np.zeros((frames, len(CMU_RIG), 3))
    euler[:, 0, 1] = np.linspace(0, 90, frames)  # a slow turn
    root = np.stack([np.zeros(frames), np.full(frames, 16.5), np.linspace(0, 20, frames)], -1)
    names, parents, offsets = zip(*CMU_RIG, strict=True)
    write_bvh(src / "01_01.bvh", names, parents, np.array(offsets, float), euler, "ZYX", root, 120)
    _run(commands, src, tmp_path / "out", "--min-length", 10)
    (info,) = json.loads((tmp_path / "out" / "index.json").read_text())["files"]
    assert (info["joint_map"], info["units"], info["up"]) == ("cmu", "cmu", "y")
    assert 1.3 < info["height_m"] < 1.5


def write_round_trip_files(directory: Path) -> list[Path]:
    """The round trip's BVH files in `directory` (the README's worked example)."""
    clips = load_clips()
    written = []
    for rel, (clip, tile, fps, scale, z_up, shift) in ROUND_TRIP.items():
        (directory / rel).parent.mkdir(parents=True, exist_ok=True)
        write_joints_bvh(
            directory / rel,
            clip_at(clips[clip], tile, fps),
            fps,
            scale=scale,
            z_up=z_up,
            shift=shift,
            seed=shift,
        )
        written.append(directory / rel)
    return written


if __name__ == "__main__":  # python tests/test_prepare.py DIR: write the round trip's BVH files into DIR
    import sys

    for path in write_round_trip_files(Path(sys.argv[1] if len(sys.argv) > 1 else "mocap")):
        print(path)
