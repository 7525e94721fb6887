"""Motion features: the HumanML3D feature layout (and, later, joints <-> features)."""

from motion_rvq.features.layout import KIT21_LAYOUT, ROOT, SMPL22_LAYOUT, FeatureLayout, layout_for_dim

__all__ = ["KIT21_LAYOUT", "ROOT", "SMPL22_LAYOUT", "FeatureLayout", "layout_for_dim"]
