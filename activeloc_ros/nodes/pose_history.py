"""
The robot poses the kf node keeps, to find the rig pose of a measurement by its stamp.

The stereo sensor stamps a measurement with the stamp of the robot_pose it took the picture
from, so the pose whose stamp is nearest the measurement's, within a tolerance, is that
pose. A measurement newer than every pose held (beyond the tolerance) may be waiting for a
pose still on its way: :meth:`PoseHistory.lookup` says so instead of refusing it.

Each pose is the RIG's: centre (2,), heading and the rig pose covariance S (3, 3) over
(c_x, c_y, h) (None: exact), which the kf fuses into the measurement.
"""

from collections import deque
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

POSE_HISTORY = 200
"""Poses kept (2 s of a 100 Hz robot_pose)."""

FOUND, WAIT, NONE = 'found', 'wait', 'none'


@dataclass
class PoseLookup:
    """
    Outcome of a lookup: FOUND with `pose` (centre (2,), heading), WAIT, or NONE (reason).

    `cov` is the rig pose covariance (3, 3) of a pose found (None: exact).
    """

    outcome: str
    pose: Optional[Tuple[np.ndarray, float]] = None
    reason: str = ''
    cov: Optional[np.ndarray] = None


class PoseHistory:
    """The last `maxlen` poses (stamp ns, centre (2,), heading, cov), in arrival order."""

    def __init__(self, maxlen: int = POSE_HISTORY):
        self._poses = deque(maxlen=maxlen)

    def __len__(self) -> int:
        """Return the number of poses held."""
        return len(self._poses)

    def __contains__(self, stamp_ns: int) -> bool:
        """Return True if a pose with exactly this stamp (ns) is held."""
        return any(p[0] == stamp_ns for p in self._poses)

    def add(self, stamp_ns: int, centre, heading: float, cov=None) -> None:
        """Keep one pose, cov (3, 3) or None (the oldest is dropped once `maxlen` are held)."""
        cov = None if cov is None else np.array(cov, dtype=float)
        self._poses.append((int(stamp_ns), np.asarray(centre, dtype=float), float(heading),
                            cov))

    def lookup(self, stamp_ns: int, tolerance_ns: int) -> PoseLookup:
        """
        Return the pose whose stamp is nearest `stamp_ns`, within `tolerance_ns`.

        WAIT when no pose is held yet, or every pose is older than stamp - tolerance (a
        later pose may still match); NONE, with the reason, when the nearest pose is too far.
        """
        if not self._poses or max(p[0] for p in self._poses) < stamp_ns - tolerance_ns:
            return PoseLookup(WAIT)
        nearest = min(self._poses, key=lambda p: abs(p[0] - stamp_ns))
        gap = nearest[0] - stamp_ns
        if abs(gap) > tolerance_ns:
            return PoseLookup(NONE, reason=f'no robot_pose within {tolerance_ns * 1e-9:g} s of '
                                           f'stamp {stamp_ns * 1e-9:.9f} (nearest '
                                           f'{gap * 1e-9:+.3g} s away)')
        return PoseLookup(FOUND, (nearest[1], nearest[2]), cov=nearest[3])
