"""
Perception: from a stereo detector's pictures to updated target beliefs (ROS-free).

:mod:`.stereo_detections` (the wire's pixel triples and intrinsics), :mod:`.association`
(JPDA marginals and a global nearest neighbour), :mod:`.frontend` (triangulate, gate,
associate, update) and :mod:`.camera_sim` (a simulated camera that sees every target in
view, clutter and noise).
"""

from activeloc_ros.perception.association import gnn, jpda
from activeloc_ros.perception.camera_sim import simulate_picture, SimulatedPicture
from activeloc_ros.perception.frontend import (
    ASSOCIATIONS, PictureReport, StereoFrontEnd, TargetOutcome,
)
from activeloc_ros.perception.stereo_detections import CLUTTER, INVALID, StereoIntrinsics

__all__ = ['ASSOCIATIONS', 'CLUTTER', 'INVALID', 'PictureReport', 'SimulatedPicture',
           'StereoFrontEnd', 'StereoIntrinsics', 'TargetOutcome', 'gnn', 'jpda',
           'simulate_picture']
