"""
A simulated stereo camera that reports every target in view, clutter and pixel noise.

What a real camera and detector deliver (README, "Detections"): one picture gives a
detection of each target in sight (with probability 1 - dropout), in no particular order and
without its name, plus false detections, a Poisson number of mean ``clutter_rate`` per
picture, uniform over the region the picture can measure (the triangle of
:func:`~activeloc_ros.estimation.detection.measurable_area`). A target's detection is the
model's: :meth:`~activeloc_ros.estimation.stereo.StereoModel.simulate` from the TRUE rig pose
(visibility, dropout, noise), expressed as the pixels the camera saw (the columns are the
same whatever pose the robot believes it had). Rows: c_y for a target (the planar model has
no height), uniform over the image for clutter.

Obstacles (``world``, a :class:`~activeloc_ros.world.world.World`, or None for free space):
a target is in sight (:func:`in_sight`) when it is visible and the true camera centre sees
it (World.sees: the exact segment, the target's own cell spared); one hidden behind a wall
yields nothing and draws nothing. Clutter does not depend on the world.

Random draws, in this order per picture: for each target of the mission in order, if it is
in sight, one uniform of the dropout stream and, if not dropped, the target's noise as
``simulate`` draws it from the target's stream; then from the clutter stream the count, 3
uniforms per false detection (depth, lateral, row) and, if the picture has any detection,
one permutation of them (the count is not drawn when clutter_rate is 0).
A target's n-th detection so draws the same noise whatever else is in the picture.
"""

from dataclasses import dataclass
import math
from typing import Optional, Sequence

from activeloc_ros.estimation.pixel_filter import pixels_from_point
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.perception.stereo_detections import CLUTTER, StereoIntrinsics
import numpy as np


def clutter_stream(seed: int) -> np.random.Generator:
    """Return the Generator of a camera's false detections (count, positions, order)."""
    return np.random.default_rng([int(seed), (1 << 30) + 3])


@dataclass
class SimulatedPicture:
    """
    One simulated picture: image detections (N, 3) (u_L, v, u_R) and their truth.

    labels (N,): the index of the target each detection is of, or CLUTTER. detected: the
    indices of the targets detected; dropped: in sight but dropped (dropout) or lost to
    pixel noise below d_min.
    """

    detections: np.ndarray
    labels: np.ndarray
    detected: list
    dropped: list


def in_sight(stereo: StereoModel, truth, centre, heading, world=None) -> bool:
    """
    Return whether a camera at the TRUE pose (centre (2,), heading) can measure truth (2,).

    Visible (StereoModel.visible: in front, in the field of view, disparity >= d_min) and,
    with a world, in line of sight (World.sees(centre, truth)); dropout and pixel noise come
    after. The simulated picture, the direct loop and the stereo sensor node all ask this.
    """
    if not bool(stereo.visible(truth, centre, heading)):
        return False
    # the segment test only for a visible target: it costs far more than visible
    return world is None or bool(world.sees(centre, truth))


def simulate_picture(stereo: StereoModel, intrinsics: StereoIntrinsics, truths,
                     true_rig, noise_rngs: Sequence[np.random.Generator],
                     dropout_rng: np.random.Generator, clutter_rng: np.random.Generator,
                     mode: str = 'pixel', dropout: float = 0.0, clutter_rate: float = 0.0,
                     believed_rig: Optional[tuple] = None, world=None) -> SimulatedPicture:
    """
    Return the detections of one picture of targets at `truths` (M, 2) (module docstring).

    :param true_rig: (centre (2,), heading) the picture is taken from.
    :param believed_rig: the pose the robot believes it had, or None (the true one); it
        changes nothing the camera sees, only how simulate expresses the point.
    :param clutter_rate: mean number of false detections per picture (>= 0).
    :param world: the World whose obstacles hide targets, or None for free space.
    """
    if not (math.isfinite(clutter_rate) and clutter_rate >= 0.0):
        raise ValueError(f'clutter_rate must be a finite number >= 0, got {clutter_rate!r}')
    centre, heading = np.asarray(true_rig[0], dtype=float), float(true_rig[1])
    believed = (centre, heading) if believed_rig is None else \
        (np.asarray(believed_rig[0], dtype=float), float(believed_rig[1]))
    columns, labels, detected, dropped = [], [], [], []
    for i, truth in enumerate(np.asarray(truths, dtype=float)):
        if not in_sight(stereo, truth, centre, heading, world):
            continue
        if dropout_rng.random() < dropout:
            dropped.append(i)
            continue
        measured = stereo.simulate(truth, centre, heading, noise_rngs[i], mode=mode,
                                   believed=believed)
        if measured is None:
            dropped.append(i)
            continue
        columns.append(pixels_from_point(stereo, measured[0], *believed))
        labels.append(i)
        detected.append(i)
    rows = [intrinsics.cy] * len(columns)
    n_clutter = int(clutter_rng.poisson(clutter_rate)) if clutter_rate > 0.0 else 0
    if n_clutter:
        z_max = stereo.f * stereo.b / stereo.d_min
        u = clutter_rng.random((n_clutter, 3))
        Z = z_max * np.sqrt(u[:, 0])  # uniform over the triangle: P(Z <= z) = (z / z_max)^2
        X = (2.0 * u[:, 1] - 1.0) * Z * math.tan(stereo.half_fov)
        columns += list(stereo.project(np.stack([X, Z], -1)))
        labels += [CLUTTER] * n_clutter
        rows += list(u[:, 2] * intrinsics.height)
    if not columns:
        return SimulatedPicture(np.zeros((0, 3)), np.zeros(0, dtype=int), detected, dropped)
    order = clutter_rng.permutation(len(columns))
    image = intrinsics.to_image(np.array(columns)[order], np.array(rows)[order])
    return SimulatedPicture(image, np.array(labels, dtype=int)[order], detected, dropped)
