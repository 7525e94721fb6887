"""Motion features: HumanML3D-compatible joints <-> features, skeletons and the feature layout.

```python
from motion_rvq.features import joints_to_features, recover_joints
feats = joints_to_features(joints)                      # (T, 22, 3) metres, Y up -> (T-1, 263) float32
joints = recover_joints(feats)                          # (..., T, 263) -> (..., T, 22, 3)
feats = joints_to_features(kit_joints, skeleton="kit21")  # (T, 21, 3) -> (T-1, 251)
```

Quaternion, rotation-matrix and 6D helpers live in `motion_rvq.features.quaternion`.
"""

from motion_rvq.features.humanml3d import (
    foot_contacts,
    joints_to_features,
    mirror_joints,
    normalize_motion_positions,
    recover_joints,
    recover_root,
    retarget_joints,
)
from motion_rvq.features.layout import KIT21_LAYOUT, ROOT, SMPL22_LAYOUT, FeatureLayout, layout_for_dim
from motion_rvq.features.skeleton import (
    KIT21_SKELETON,
    SMPL22_SKELETON,
    FacingJoints,
    Skeleton,
    forward_kinematics,
    get_skeleton,
    inverse_kinematics,
)

__all__ = [
    "KIT21_LAYOUT",
    "KIT21_SKELETON",
    "ROOT",
    "SMPL22_LAYOUT",
    "SMPL22_SKELETON",
    "FacingJoints",
    "FeatureLayout",
    "Skeleton",
    "foot_contacts",
    "forward_kinematics",
    "get_skeleton",
    "inverse_kinematics",
    "joints_to_features",
    "layout_for_dim",
    "mirror_joints",
    "normalize_motion_positions",
    "recover_joints",
    "recover_root",
    "retarget_joints",
]
