"""A capsule body proxy of a BODY25 skeleton, for rendering person masks without a body model.

Until the fitting stage renders its parametric models, the feedback stage renders each
tracked skeleton as capsules: one per bone below, with a radius in metres (an average adult;
only the silhouette's rough extent matters for the soft occupancy).
"""

from __future__ import annotations

import numpy as np

from appliance.skeletons import body25 as B

_J = B.JOINT_INDEX

#: (joint a, joint b, radius metres) of the proxy's capsules.
CAPSULES: tuple[tuple[int, int, float], ...] = (
    (_J["neck"], _J["mid_hip"], 0.14),                      # trunk
    (_J["r_shoulder"], _J["l_shoulder"], 0.07),
    (_J["r_hip"], _J["l_hip"], 0.09),
    (_J["r_shoulder"], _J["r_elbow"], 0.05), (_J["r_elbow"], _J["r_wrist"], 0.045),
    (_J["l_shoulder"], _J["l_elbow"], 0.05), (_J["l_elbow"], _J["l_wrist"], 0.045),
    (_J["r_hip"], _J["r_knee"], 0.075), (_J["r_knee"], _J["r_ankle"], 0.055),
    (_J["l_hip"], _J["l_knee"], 0.075), (_J["l_knee"], _J["l_ankle"], 0.055),
    (_J["r_ankle"], _J["r_bigtoe"], 0.04), (_J["l_ankle"], _J["l_bigtoe"], 0.04),
    (_J["neck"], _J["nose"], 0.10),                         # head
)


def capsules_array() -> tuple[np.ndarray, np.ndarray]:
    """((C, 2) int64 joint pairs, (C,) float64 radii in metres) of :data:`CAPSULES`."""
    pairs = np.array([(a, b) for a, b, _ in CAPSULES], dtype=np.int64)
    radii = np.array([r for _, _, r in CAPSULES], dtype=np.float64)
    return pairs, radii
