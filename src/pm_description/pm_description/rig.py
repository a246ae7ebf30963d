"""The rig's URDF (``urdf/pm_rig.urdf``): its names and where the file is (no rclpy).

The one actuated joint, :data:`JOINT_NAME`, is prismatic; its position is the
normalized contraction ``x = x_s - x0`` of (2) in metres, its velocity ``x2``
in m/s -- the values a ``sensor_msgs/JointState`` for the rig carries.  The
URDF's header comment states the mapping and the limits.
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["JOINT_NAME", "BASE_FRAME", "LOAD_FRAME", "URDF_FILE", "urdf_path"]

JOINT_NAME = "pm_contraction_joint"
BASE_FRAME = "pm_base_link"
LOAD_FRAME = "pm_load_link"
URDF_FILE = "pm_rig.urdf"


def urdf_path() -> Path:
    """Path of the shipped rig URDF.

    Looked up as :func:`pm_description.scenario.paper_scenario_path` looks up
    scenarios: the source tree (and so an editable install) first, then the
    ``share/pm_description`` of the running environment (a pip install), then
    the ament index (a colcon install).
    """
    candidates = [Path(__file__).resolve().parent.parent / "urdf" / URDF_FILE,
                  Path(sys.prefix) / "share" / "pm_description" / "urdf" / URDF_FILE]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory("pm_description")) / "urdf"
                          / URDF_FILE)
    except Exception:  # noqa: BLE001 - no ament index here; the paths above are all there is
        pass
    for c in candidates:
        if c.is_file():
            return c
    raise FileNotFoundError(f"no {URDF_FILE}; looked in " + ", ".join(str(c) for c in candidates))
