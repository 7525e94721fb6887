"""Procedural motion on the SMPL-22 skeleton (data=synthetic): small, fast, made on the fly.

```python
from datamodules.synthetic import KINDS, build_synthetic_dataset, generate_motion, generate_motions
joints = generate_motion("walk", np.random.default_rng(0), num_frames=120)   # (120, 22, 3) metres, Y up
motions = generate_motions(num_motions=12, seed=0)                           # list of SyntheticMotion
data_dir = build_synthetic_dataset("data/synthetic", num_motions=64, seed=0)  # HumanML3D layout, cached
```

Kinds: walk, run, turn (walking along a curve), jump (repeated jumps in place or forward),
wave and reach (standing, one arm gesturing). Every motion is a rest pose with SMPL-like bone
offsets (scaled by a random body size) driven through `forward_kinematics` by smooth local
joint rotations (sinusoidal gait cycles, smooth bumps, slow random wobble) and a root
trajectory: the heading (turn rate) integrated over time; the height keeping the lowest foot
point on the floor, plus flight for runs and jumps; on the ground the planted foot carrying
the body along (no foot skating, so contacts are real), in the air a set drift. Random
parameters per motion: stride and cadence (their product the speed; the hip swing follows
from the stride and leg length), turn rate, joint amplitudes, body scale, start position and
heading, duration (40..196 frames at 20 fps, HumanML3D's range).

Joint rotations follow the project's forward kinematics: the rotation stored at joint j turns
the bone that ends at j; every chain starts at the root's rotation, so the arm chains are
given the accumulated spine rotation at their first bone (the collar) to follow the torso.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from datamodules.cache import MotionSet, build_cached
from motion_rvq.features import SMPL22_SKELETON, forward_kinematics
from motion_rvq.features.quaternion import qmul

BUILDER_NAME = "synthetic"
BUILDER_VERSION = 1
FPS = 20
KINDS = ("walk", "run", "turn", "jump", "wave", "reach")
MIN_FRAMES, MAX_FRAMES = 40, 196

# Rest pose (metres): a neutral SMPL-sized body standing with its arms hanging, facing +Z,
# its left side +X, Y up. Row j is joint j relative to its parent (row 0, the pelvis, unused).
# fmt: off
REST_OFFSETS = np.array([
    [0.000, 0.000, 0.000],    # 0 pelvis
    [0.060, -0.090, 0.000],   # 1 left hip
    [-0.060, -0.090, 0.000],  # 2 right hip
    [0.000, 0.120, -0.030],   # 3 spine1
    [0.010, -0.385, 0.005],   # 4 left knee
    [-0.010, -0.385, 0.005],  # 5 right knee
    [0.000, 0.135, 0.020],    # 6 spine2
    [0.000, -0.420, -0.035],  # 7 left ankle
    [0.000, -0.420, -0.035],  # 8 right ankle
    [0.000, 0.055, 0.005],    # 9 spine3
    [0.020, -0.060, 0.125],   # 10 left foot
    [-0.020, -0.060, 0.125],  # 11 right foot
    [0.000, 0.210, -0.030],   # 12 neck
    [0.075, 0.115, -0.020],   # 13 left collar
    [-0.075, 0.115, -0.020],  # 14 right collar
    [0.000, 0.090, 0.050],    # 15 head
    [0.115, 0.045, -0.015],   # 16 left shoulder
    [-0.115, 0.045, -0.015],  # 17 right shoulder
    [0.020, -0.260, -0.010],  # 18 left elbow
    [-0.020, -0.260, -0.010], # 19 right elbow
    [0.000, -0.250, 0.020],   # 20 left wrist
    [0.000, -0.250, 0.020],   # 21 right wrist
])
# fmt: on

LEFT, RIGHT = 1.0, -1.0  # the sign of a side's x in the rest pose
_LEG = {LEFT: (4, 7, 10), RIGHT: (5, 8, 11)}  # joints ending the thigh, shin and foot
_ARM = {LEFT: (13, 16, 18, 20), RIGHT: (14, 17, 19, 21)}  # collar, shoulder, elbow, wrist
_SPINE = (3, 6, 9)
_FLOOR_POINTS = (7, 8, 10, 11)  # ankles and balls of the feet
_MOTION_STREAM, _SPLIT_STREAM = 0, 1
_LEG_LENGTH = float(-REST_OFFSETS[[4, 7, 10], 1].sum())  # hip to ball of the foot, at scale 1


class SyntheticMotion(NamedTuple):
    """One generated motion: its name, kind and joints (T, 22, 3) float64, metres, Y up."""

    name: str
    kind: str
    joints: np.ndarray


# ----------------------------------------------------------------------------- small helpers


def _about(axis: int, angle: np.ndarray | float) -> np.ndarray:
    """Quaternions turning by `angle` radians about coordinate axis 0, 1 or 2: (...) -> (..., 4).

    A scalar angle gives one (4,) quaternion, which broadcasts against (T, 4) ones.
    """
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros((*angle.shape, 4))
    q[..., 0] = np.cos(angle / 2)
    q[..., 1 + axis] = np.sin(angle / 2)
    return q


def _chain(*quaternions: np.ndarray) -> np.ndarray:
    """The product q1 q2 ... (apply the last first): each (T, 4) -> (T, 4)."""
    out = quaternions[0]
    for q in quaternions[1:]:
        out = qmul(out, q)
    return out


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, 3x^2 - 2x^3 between: (...) -> (...)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _bump(u: np.ndarray, start: float, stop: float) -> np.ndarray:
    """sin^2 bump rising from 0 at `start` to 1 midway and back to 0 at `stop`: (...) -> (...)."""
    x = (u - start) / (stop - start)
    return np.where((x > 0) & (x < 1), np.sin(np.pi * np.clip(x, 0, 1)) ** 2, 0.0)


def _wobble(rng: np.random.Generator, t: np.ndarray, amplitude: float) -> np.ndarray:
    """Slow smooth random variation: two sinusoids of 0.15..0.8 Hz, (T,) -> (T,) radians."""
    freq = rng.uniform(0.15, 0.8, size=2)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    weight = rng.uniform(0.5, 1.0, size=2)
    return amplitude * (weight[:, None] * np.sin(2 * np.pi * freq[:, None] * t + phase[:, None])).mean(0)


def _envelope(t: np.ndarray, start: float, stop: float, ramp: float) -> np.ndarray:
    """1 between `start` and `stop`, with smooth ramps of `ramp` seconds before and after."""
    return _smoothstep((t - start) / ramp + 1) * (1 - _smoothstep((t - stop) / ramp))


class _Body:
    """Local rotations (T, 22, 4) of one motion, set limb by limb (identity until set)."""

    def __init__(self, num_frames: int) -> None:
        self.local = np.zeros((num_frames, 22, 4))
        self.local[..., 0] = 1.0

    def root(self, yaw: np.ndarray, twist: np.ndarray, tilt: np.ndarray | float, roll: np.ndarray) -> None:
        """Pelvis: heading `yaw` about +Y, then twist (Y), forward tilt (X), roll (Z); radians (T,)."""
        self.local[:, 0] = _chain(_about(1, yaw + twist), _about(0, tilt), _about(2, roll))

    def spine(
        self, lean: np.ndarray, twist: np.ndarray, side_bend: np.ndarray | float, nod: np.ndarray
    ) -> None:
        """Spread a forward lean, twist and side bend over the three spine bones; nod the head."""
        for j in _SPINE:
            self.local[:, j] = _chain(_about(1, twist / 3), _about(0, lean / 3), _about(2, side_bend / 3))
        self.local[:, 12] = _about(0, nod - 0.6 * lean)
        self.local[:, 15] = _about(0, 0.5 * nod)
        torso = _chain(*(self.local[:, j] for j in _SPINE))
        for side in (LEFT, RIGHT):
            self.local[:, _ARM[side][0]] = torso  # the arm chains start at the root: follow the torso

    def leg(self, side: float, flex: np.ndarray, knee: np.ndarray, ankle: np.ndarray, spread: float) -> None:
        """Hip flexion (thigh forward), knee flexion (shin back), ankle (toes down), outward spread."""
        thigh, shin, foot = _LEG[side]
        self.local[:, thigh] = _chain(_about(2, side * spread), _about(0, -flex))
        self.local[:, shin] = _about(0, knee)
        self.local[:, foot] = _about(0, ankle)

    def arm(
        self,
        side: float,
        flex: np.ndarray,
        abduct: np.ndarray,
        elbow: np.ndarray,
        *,
        elbow_in_plane: bool = False,
    ) -> None:
        """Shoulder flexion (arm forward), abduction (arm out to the side), elbow bend.

        elbow_in_plane: bend the forearm in the plane of the abduction (a wave) instead of
        forward (a hinge elbow hanging down).
        """
        _, _, upper, fore = _ARM[side]
        self.local[:, upper] = _chain(_about(2, side * abduct), _about(0, -flex))
        self.local[:, fore] = _about(2, side * elbow) if elbow_in_plane else _about(0, -elbow)


def _place(
    rng: np.random.Generator, body: _Body, offsets: np.ndarray, air: np.ndarray, drift: np.ndarray
) -> np.ndarray:
    """Joints (T, 22, 3): forward kinematics, put on the floor and carried along by the feet.

    Vertically the lowest foot point touches the floor, raised by `air` (T,) metres. Horizontally,
    from a random start, the planted foot carries the body: between two frames on the ground
    (air == 0 in both) the root moves so that the lowest foot point stays put (no foot
    skating; the speed follows from stride and cadence); in the air it moves by `drift`
    (T, 2) metres per frame (x, z).
    """
    num_frames = body.local.shape[0]
    joints = forward_kinematics(body.local, np.zeros((num_frames, 3)), offsets, SMPL22_SKELETON)
    floor = joints[:, list(_FLOOR_POINTS)]  # (T, 4, 3)
    lowest = floor[..., 1].argmin(axis=1)
    frames = np.arange(num_frames - 1)
    planted = floor[frames + 1, lowest[:-1]][:, [0, 2]] - floor[frames, lowest[:-1]][:, [0, 2]]
    grounded = (air[:-1] <= 0) & (air[1:] <= 0)
    step = np.where(grounded[:, None], -planted, drift[:-1])
    root_xz = rng.uniform(-2.0, 2.0, size=2) + np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    joints[..., 1] += (air - floor[np.arange(num_frames), lowest, 1])[:, None]
    joints[..., 0] += root_xz[:, None, 0]
    joints[..., 2] += root_xz[:, None, 1]
    return joints


def _forward(yaw: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Steps (T, 2) of `speed` (T,) m/s along heading `yaw` (T,), in metres per frame (x, z)."""
    return speed[:, None] * np.stack([np.sin(yaw), np.cos(yaw)], axis=-1) / FPS


def _heading_start(rng: np.random.Generator) -> float:
    return float(rng.uniform(-np.pi, np.pi))


# ----------------------------------------------------------------------------- the kinds


def _locomotion(rng: np.random.Generator, t: np.ndarray, kind: str, scale: float) -> np.ndarray:
    """Walk, run or turn: a gait cycle of both legs in antiphase, arms swinging against them."""
    running = kind == "run"
    leg = scale * _LEG_LENGTH
    if running:
        stride, cadence = scale * rng.uniform(2.1, 2.8), rng.uniform(1.3, 1.5)  # m per gait cycle, cycles/s
        ground_share = 0.6  # the body flies part of each step: the feet cover less than the stride
        knee_swing, knee_stance = rng.uniform(1.4, 1.9), rng.uniform(0.3, 0.5)
        lean, elbow, flight = rng.uniform(0.12, 0.25), rng.uniform(1.2, 1.6), 0.06
    else:
        stride = scale * (rng.uniform(0.8, 1.2) if kind == "turn" else rng.uniform(1.0, 1.45))
        cadence, ground_share = rng.uniform(0.85, 1.05), 1.0
        knee_swing, knee_stance = rng.uniform(0.9, 1.15), rng.uniform(0.05, 0.15)
        lean, elbow, flight = rng.uniform(0.0, 0.06), rng.uniform(0.15, 0.4), 0.0
    speed = stride * cadence
    # Two steps per cycle, each covering 2 leg sin(hip): the stance foot roughly stays put.
    hip = float(np.arcsin(min(0.9, ground_share * stride / (4 * leg))))
    arm_swing = 0.8 * hip
    turn_rate = rng.choice([-1, 1]) * rng.uniform(0.6, 1.4) if kind == "turn" else rng.uniform(-0.1, 0.1)
    yaw = _heading_start(rng) + turn_rate * t + _wobble(rng, t, 0.05)
    phase = rng.uniform(0, 2 * np.pi) + 2 * np.pi * cadence * t
    speed_t = speed * (1 + 0.05 * np.sin(phase))

    body = _Body(len(t))
    pelvis_twist = 0.25 * hip * np.sin(phase)
    body.root(yaw, pelvis_twist, 0.5 * lean, 0.04 * np.cos(phase))
    bank = -0.3 * turn_rate * speed / 1.5  # lean into the turn
    body.spine(0.5 * lean + _wobble(rng, t, 0.03), -1.4 * pelvis_twist, bank, _wobble(rng, t, 0.05))
    for side, offset in ((LEFT, 0.0), (RIGHT, np.pi)):
        p = phase + offset
        flex = hip * np.sin(p) + (0.15 if running else 0.0)
        knee = knee_stance + (knee_swing - knee_stance) * ((1 + np.cos(p + 0.3)) / 2) ** 3
        push = 0.35 * _bump(np.mod(p, 2 * np.pi), 1.2 * np.pi, 1.75 * np.pi)  # toe-off
        body.leg(side, flex, knee, flex - knee + push, spread=0.03)
        arm_flex = -arm_swing * np.sin(p) + (0.25 if running else 0.05)
        body.arm(side, arm_flex, 0.12 + _wobble(rng, t, 0.04), elbow + 0.2 * elbow * np.sin(p))
    # Runs fly around the moment one foot pushes off and the other is about to land, twice a cycle.
    air = flight * scale * _bump(np.mod(2 * phase, 2 * np.pi), 0.65 * np.pi, 1.35 * np.pi)
    return _place(rng, body, REST_OFFSETS * scale, air, _forward(yaw, speed_t))


def _jump(rng: np.random.Generator, t: np.ndarray, scale: float) -> np.ndarray:
    """Repeated jumps: crouch, arms back, take off with arms up, fly, land in a crouch, recover."""
    period, height = rng.uniform(1.0, 1.4), scale * rng.uniform(0.15, 0.45)
    distance, depth = scale * rng.uniform(0.0, 0.7), rng.uniform(0.6, 1.0)
    cycles = (t + rng.uniform(0, period)) / period
    u = np.mod(cycles, 1.0)
    crouch = depth * (_bump(u, 0.1, 0.42) + 0.8 * _bump(u, 0.72, 0.98))
    flight = (u - 0.45) / 0.27
    air = np.where((flight > 0) & (flight < 1), height * 4 * flight * (1 - flight), 0.0)
    tuck = 0.3 * _bump(u, 0.5, 0.68)

    yaw = _heading_start(rng) + _wobble(rng, t, 0.05)
    body = _Body(len(t))
    body.root(yaw, _wobble(rng, t, 0.03), 0.0, _wobble(rng, t, 0.02))
    body.spine(0.6 * crouch + _wobble(rng, t, 0.03), _wobble(rng, t, 0.05), 0.0, _wobble(rng, t, 0.05))
    for side in (LEFT, RIGHT):
        flex = 0.9 * crouch + tuck
        knee = 1.8 * crouch + 1.5 * tuck
        toe_push = 0.4 * _bump(u, 0.38, 0.55)
        body.leg(side, flex, knee, flex - knee + toe_push, spread=0.05)
        arm_flex = -0.7 * _bump(u, 0.05, 0.45) + 2.4 * _bump(u, 0.35, 0.8)
        body.arm(side, arm_flex, 0.15 + _wobble(rng, t, 0.05), 0.3 + 0.3 * crouch)
    travel = distance * (np.floor(cycles) + _smoothstep(flight))
    return _place(rng, body, REST_OFFSETS * scale, air, _forward(yaw, np.gradient(travel) * FPS))


def _standing(rng: np.random.Generator, t: np.ndarray) -> _Body:
    """A body standing with a slight sway and bent knees; the other limbs still unset."""
    yaw = _heading_start(rng) + _wobble(rng, t, 0.08)
    body = _Body(len(t))
    body.root(yaw, _wobble(rng, t, 0.05), _wobble(rng, t, 0.03), _wobble(rng, t, 0.04))
    for side in (LEFT, RIGHT):
        flex = 0.06 + _wobble(rng, t, 0.04)
        knee = 0.1 + _wobble(rng, t, 0.05) ** 2
        body.leg(side, flex, knee, flex - knee, spread=rng.uniform(0.03, 0.1))
    return body


def _gesture(rng: np.random.Generator, t: np.ndarray, kind: str, scale: float) -> np.ndarray:
    """Wave (arm raised, forearm swinging side to side) or reach (arm out to a target and back)."""
    body = _standing(rng, t)
    side = float(rng.choice([LEFT, RIGHT]))
    duration = float(t[-1])
    lean = _wobble(rng, t, 0.04)
    twist = _wobble(rng, t, 0.05)
    if kind == "wave":
        start = rng.uniform(0.0, 0.2) * duration
        stop = max(start + 0.8, duration - rng.uniform(0.3, 0.8))
        up = _envelope(t, start + 0.5, stop - 0.5, 0.5)
        swing = rng.uniform(0.3, 0.5) * np.sin(2 * np.pi * rng.uniform(1.5, 3.0) * t)
        body.arm(
            side,
            up * rng.uniform(0.0, 0.4),
            0.1 + up * rng.uniform(1.9, 2.4),
            up * (0.7 + swing),
            elbow_in_plane=True,
        )
    else:
        count = 1 if duration < 4 else int(rng.integers(1, 3))
        reach = np.zeros_like(t)
        for k in range(count):
            a, b = duration * k / count, duration * (k + 1) / count
            reach = np.maximum(reach, _envelope(t, a + 0.35 * (b - a), a + 0.65 * (b - a), 0.25 * (b - a)))
        flex_target, spread_target = rng.uniform(1.2, 2.2), rng.uniform(-0.3, 0.5)
        body.arm(side, reach * flex_target, 0.1 + reach * spread_target, 0.35 * (1 - reach) + 0.05)
        lean = lean + reach * rng.uniform(0.1, 0.35)
        twist = twist - side * reach * 0.25
    other = -side
    body.arm(
        other, 0.05 + _wobble(rng, t, 0.1), 0.12 + _wobble(rng, t, 0.04), 0.2 + _wobble(rng, t, 0.1) ** 2
    )
    body.spine(lean, twist, _wobble(rng, t, 0.03), _wobble(rng, t, 0.08))
    return _place(rng, body, REST_OFFSETS * scale, np.zeros_like(t), np.zeros((len(t), 2)))


# ----------------------------------------------------------------------------- public API


def generate_motion(kind: str, rng: np.random.Generator, num_frames: int) -> np.ndarray:
    """One random motion of `kind` (one of KINDS): (num_frames, 22, 3) float64, metres, Y up, 20 fps.

    The body scale, speeds, amplitudes, start position and heading are drawn from `rng`.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown synthetic motion kind {kind!r}; known kinds: {list(KINDS)}")
    if num_frames < 2:
        raise ValueError(f"num_frames={num_frames}: a motion needs at least 2 frames")
    t = np.arange(num_frames) / FPS
    scale = float(rng.uniform(0.85, 1.15))
    if kind in ("walk", "run", "turn"):
        return _locomotion(rng, t, kind, scale)
    if kind == "jump":
        return _jump(rng, t, scale)
    return _gesture(rng, t, kind, scale)


def generate_motions(
    num_motions: int,
    seed: int = 0,
    kinds: tuple[str, ...] = KINDS,
    min_frames: int = MIN_FRAMES,
    max_frames: int = MAX_FRAMES,
) -> list[SyntheticMotion]:
    """`num_motions` motions, kinds taken in turn, lengths uniform in [min_frames, max_frames].

    Motion i (named f"{kind}_{i:04d}") depends only on (seed, i): asking for more motions
    keeps the first ones unchanged.
    """
    if not 2 <= min_frames <= max_frames:
        raise ValueError(
            f"need 2 <= min_frames <= max_frames, got min_frames={min_frames}, max_frames={max_frames}"
        )
    motions = []
    for i in range(num_motions):
        rng = np.random.default_rng([seed, _MOTION_STREAM, i])
        kind = kinds[i % len(kinds)]
        num_frames = int(rng.integers(min_frames, max_frames + 1))
        motions.append(SyntheticMotion(f"{kind}_{i:04d}", kind, generate_motion(kind, rng, num_frames)))
    return motions


def split_names(
    names: list[str], seed: int, val_fraction: float, test_fraction: float
) -> dict[str, list[str]]:
    """A seeded random split: round(fraction * n) names each for val and test (at least one each
    when the fraction is positive), the rest train, each list in the order of `names`."""
    n = len(names)
    sizes = [max(1, round(f * n)) if f > 0 else 0 for f in (val_fraction, test_fraction)]
    if n - sum(sizes) < 1:
        raise ValueError(
            f"{n} motions cannot be split into train/val/test with val {sizes[0]} and test {sizes[1]}"
        )
    order = np.random.default_rng([seed, _SPLIT_STREAM]).permutation(n)
    val, test = set(order[: sizes[0]]), set(order[sizes[0] : sum(sizes)])
    return {
        "train": [m for i, m in enumerate(names) if i not in val and i not in test],
        "val": [m for i, m in enumerate(names) if i in val],
        "test": [m for i, m in enumerate(names) if i in test],
    }


def build_synthetic_dataset(
    data_dir: str | Path,
    num_motions: int = 64,
    seed: int = 0,
    kinds: tuple[str, ...] | list[str] = KINDS,
    min_frames: int = MIN_FRAMES,
    max_frames: int = MAX_FRAMES,
    val_fraction: float = 0.1,
    test_fraction: float = 0.1,
) -> Path:
    """Write (or find cached) `num_motions` synthetic motions in the HumanML3D layout; see
    `datamodules.cache`. Splits are seeded random, 80/10/10 by default."""
    kinds = tuple(kinds)
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown or not kinds:
        raise ValueError(f"kinds={list(kinds)}: expected a non-empty list of {list(KINDS)}")
    params = {"num_motions": num_motions, "seed": seed, "kinds": list(kinds), "min_frames": min_frames,
              "max_frames": max_frames, "val_fraction": val_fraction, "test_fraction": test_fraction, "fps": FPS}  # fmt: skip

    def make() -> MotionSet:
        motions = generate_motions(num_motions, seed, kinds, min_frames, max_frames)
        splits = split_names([m.name for m in motions], seed, val_fraction, test_fraction)
        return MotionSet({m.name: m.joints for m in motions}, splits)

    return build_cached(
        data_dir,
        builder=BUILDER_NAME,
        version=BUILDER_VERSION,
        params=params,
        source_fingerprint="procedural",
        make=make,
        code_files=[Path(__file__)],
    )
