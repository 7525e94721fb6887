"""Where each group of a frame's features lies, named once for the whole project.

A HumanML3D-style frame for a skeleton of J joints holds, in this order:

| name         | size     | meaning                                                        |
| ------------ | -------- | -------------------------------------------------------------- |
| root_yaw_vel | 1        | root yaw velocity (rad / frame)                                |
| root_xz_vel  | 2        | root x, z velocity in the heading frame                        |
| root_height  | 1        | root height y                                                  |
| ric          | 3(J-1)   | joints 1..J-1 relative to the root's xz, in the heading frame  |
| rot6d        | 6(J-1)   | 6D local rotation of joints 1..J-1                             |
| velocity     | 3J       | velocity of every joint in the heading frame                   |
| contacts     | 4        | foot contacts, left pair then right pair                       |

`root` is the first three groups together (4 dims). SMPL-22 gives 263 dims, KIT-ML's 21 joints 251.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FeatureLayout:
    """Slices of the feature vector of a skeleton with `num_joints` joints."""

    num_joints: int

    def __post_init__(self) -> None:
        if self.num_joints < 2:
            raise ValueError(f"num_joints={self.num_joints}: a skeleton needs at least 2 joints")

    @property
    def root_yaw_vel(self) -> slice:
        return slice(0, 1)

    @property
    def root_xz_vel(self) -> slice:
        return slice(1, 3)

    @property
    def root_height(self) -> slice:
        return slice(3, 4)

    @property
    def root(self) -> slice:
        return slice(0, 4)

    @property
    def ric(self) -> slice:
        return slice(4, 4 + 3 * (self.num_joints - 1))

    @property
    def rot6d(self) -> slice:
        start = self.ric.stop
        return slice(start, start + 6 * (self.num_joints - 1))

    @property
    def velocity(self) -> slice:
        start = self.rot6d.stop
        return slice(start, start + 3 * self.num_joints)

    @property
    def contacts(self) -> slice:
        start = self.velocity.stop
        return slice(start, start + 4)

    @property
    def dim(self) -> int:
        return self.contacts.stop

    def groups(self) -> dict[str, slice]:
        """The groups that share one normalisation std (HumanML3D's Std.npy), in order."""
        return {
            "root_yaw_vel": self.root_yaw_vel,
            "root_xz_vel": self.root_xz_vel,
            "root_height": self.root_height,
            "ric": self.ric,
            "rot6d": self.rot6d,
            "velocity": self.velocity,
            "contacts": self.contacts,
        }


SMPL22_LAYOUT = FeatureLayout(22)
KIT21_LAYOUT = FeatureLayout(21)
ROOT = SMPL22_LAYOUT.root  # the same 4 dims for every skeleton


def layout_for_dim(dim: int) -> FeatureLayout:
    """The layout whose feature vector has `dim` dims (263 -> SMPL-22, 251 -> KIT-21)."""
    if dim < 23 or (dim + 1) % 12:
        raise ValueError(
            f"feature dim {dim} is not 12 * num_joints - 1 for any skeleton (263 = SMPL-22, 251 = KIT-21)"
        )
    return FeatureLayout((dim + 1) // 12)
