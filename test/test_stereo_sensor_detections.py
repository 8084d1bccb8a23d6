"""
The stereo sensor node as a camera (``report_all``): every target in view, clutter, intrinsics.

Real DDS between the node and a probe in a fresh Context. Each picture on
``stereo/detections`` is compared with :func:`simulate_picture` called here on the same
seeds (the direct loop's streams) and rig poses, so the node is the direct loop's camera;
statuses are checked against the truth geometry; the clutter counts of 200 pictures against
the Poisson mean; camera_info against the mission's intrinsics; the state file against a
restart. Waits are futures with deadlines (``mission_harness.wait_until``).
"""

import copy
import math

from activeloc_ros.direct_loop import dropout_stream, noise_streams
from activeloc_ros.estimation.stereo import heading_towards, StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    cloud_to_detections, pose2d_to_pose_stamped, pose_stamped_to_pose2d, seconds_to_stamp,
    stamp_to_seconds,
)
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from activeloc_ros.perception.camera_sim import clutter_stream, simulate_picture
from activeloc_ros.perception.stereo_detections import StereoIntrinsics
from activeloc_ros.persistence import read_state, write_state
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import mission_harness as h
import numpy as np
import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_msgs.msg import String

pytestmark = pytest.mark.ros

KEYS = ['target', 'result', 'reason', 'observation', 'stamp', 'detail']
TRUTHS = np.array([t['true_position'] for t in h.SMALL_MISSION['targets']])
# (believed base position, yaw): a seen from 8 m, a alone, b alone, both, none.
VIEWS = [((-8.0, 0.0), heading_towards([-8.0, 0.0], TRUTHS[0])), ((15.0, 0.0), math.pi),
         ((15.0, 0.0), 0.0), ((15.0, -25.0), 0.5 * math.pi), ((-8.0, 0.0), math.pi),
         ((15.0, -25.0), 0.5 * math.pi), ((15.0, 0.0), 0.0), ((-8.0, 0.0), 0.1)]
TRUE_OFFSET = (0.3, -0.2, 0.02)  # the true pose = the believed one + this (pose error)


class Camera:
    """The direct loop's camera on the node's seed: simulate_picture on the same streams."""

    def __init__(self, mission, seed):
        self.stereo = StereoModel(mission.sensor)
        self.intrinsics = StereoIntrinsics.from_sensor(mission.sensor)
        self.noise = noise_streams(seed, mission.n_targets)
        self.dropout = dropout_stream(seed)
        self.clutter = clutter_stream(seed)

    def picture(self, true_rig, believed_rig, mode, dropout, clutter_rate):
        # Which visible targets the dropout stream drops: one uniform per visible target
        # in mission order (camera_sim's documented draw order), read from a copy.
        ahead = copy.deepcopy(self.dropout)
        self.by_dropout = {i for i, truth in enumerate(TRUTHS)
                           if self.stereo.visible(truth, *true_rig) and ahead.random() < dropout}
        return simulate_picture(self.stereo, self.intrinsics, TRUTHS, true_rig, self.noise,
                                self.dropout, self.clutter, mode, dropout, clutter_rate,
                                believed_rig)


class Recorder:
    """Publishes poses and requests; records pictures, picture poses and statuses."""

    def __init__(self, ctx, probe, depth=50):
        self.probe = probe
        self.clouds, self.poses, self.arrivals = [], [], []
        kept = interface.kept(depth)  # deeper than the publisher's: the test reads them all
        probe.create_subscription(PointCloud2, interface.DETECTIONS_TOPIC, self._on_cloud,
                                  kept)
        probe.create_subscription(PoseWithCovarianceStamped,
                                  interface.STEREO_PICTURE_POSE_TOPIC, self.poses.append,
                                  kept)
        self.pose_pub = probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                               interface.ROBOT_POSE_QOS)
        self.true_pub = probe.create_publisher(PoseStamped, interface.TRUE_POSE_TOPIC,
                                               interface.TRUE_POSE_QOS)
        self.observe_pub = probe.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                                  interface.OBSERVE_TARGET_QOS)

    def _on_cloud(self, msg):
        self.clouds.append(msg)
        self.arrivals.append(self.probe.get_clock().now().nanoseconds * 1e-9)

    def results(self):
        return [v for _, v in self.probe.named('stereo_sensor')]

    def matched(self, executor, true_pose=True):
        pubs = [self.pose_pub, self.observe_pub] + ([self.true_pub] if true_pose else [])
        assert h.wait_until(executor, self.probe, lambda: all(
            p.get_subscription_count() for p in pubs))

    def observe(self, executor, name):
        count = len(self.results())
        self.observe_pub.publish(String(data=name))
        assert h.wait_until(executor, self.probe, lambda: len(self.results()) > count)
        return self.probe.named('stereo_sensor')[-1]

    def stand(self, executor, view, seconds, true_pose=True):
        """
        Publish the true pose (if any) and the believed pose of `view` at `seconds`.

        :returns: the believed PoseStamped, and the true one (the believed one if none).
        """
        (x, y), yaw = view
        stamp = seconds_to_stamp(seconds)
        believed = truth = pose2d_to_pose_stamped([x, y], yaw, stamp, 'map')
        if true_pose:
            dx, dy, dyaw = TRUE_OFFSET
            truth = pose2d_to_pose_stamped([x + dx, y + dy], yaw + dyaw, stamp, 'map')
            self.true_pub.publish(truth)
        self.pose_pub.publish(believed)
        h.spin_for(executor, self.probe, 0.05)  # the sensor receives them (same executor)
        return believed, truth


def rig_of(msg):
    """Return (centre, heading) of a PoseStamped (no camera mount), as the node parses it."""
    return pose_stamped_to_pose2d(msg)


def sensor_node(ctx, mission_path, **params):
    values = {'mission': mission_path, 'report_all': True, 'fresh_pose_timeout_s': 0.05}
    values.update(params)
    return StereoSensorNode(context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in values.items()])


def assert_same_picture(msg, expected, stamp, frame):
    assert msg.header.stamp == stamp and msg.header.frame_id == frame
    np.testing.assert_array_equal(cloud_to_detections(msg), expected.detections)


# --- the node is the direct loop's camera ----------------------------------------------------
@pytest.mark.parametrize('noise', ['gaussian', 'pixel'])
def test_report_all_pictures_are_simulate_picture_on_the_same_streams(small_mission, noise):
    mission = load_mission(small_mission)
    seed, dropout, clutter = 2, 0.25, 1.5  # a seed that drops a requested target
    camera = Camera(mission, seed)
    with h.fresh_context() as ctx:
        sensor = sensor_node(ctx, small_mission, seed=seed, noise_mode=noise,
                             dropout=dropout, clutter_rate=clutter, camera_frame='cam_test')
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)
        with h.spinning(ctx, sensor, probe) as executor:
            rec.matched(executor)
            seen, n_clutter_seen = set(), 0
            for k, view in enumerate(VIEWS):
                name = h.NAMES[k % 2]
                believed, truth = rec.stand(executor, view, 10.0 + k)
                true_rig = rig_of(truth)
                expected = camera.picture(true_rig, rig_of(believed), noise, dropout, clutter)
                status, values = rec.observe(executor, name)
                assert h.wait_until(executor, probe, lambda: len(rec.clouds) > k)
                assert_same_picture(rec.clouds[k], expected, believed.header.stamp,
                                    'cam_test')
                # The status: keys in order, the result from the truth geometry.
                assert list(values) == KEYS + ['detections', 'clutter'], values
                assert float(values['stamp']) == stamp_to_seconds(believed.header.stamp)
                assert values['observation'] == str(k + 1)
                n_clutter = int(np.sum(expected.labels < 0))
                n_clutter_seen += n_clutter
                assert (values['detections'], values['clutter']) == (
                    str(len(expected.labels)), str(n_clutter)), values
                i = h.NAMES.index(name)
                visible = bool(camera.stereo.visible(TRUTHS[i], *true_rig))
                if i in expected.detected:
                    want = ('hit', '', f'noise_mode {noise}')
                elif not visible:
                    want = ('miss', 'not visible', '')
                elif i in camera.by_dropout:
                    want = ('miss', 'dropout', '')
                else:  # visible, kept, and lost to pixel noise: the measured disparity < d_min
                    assert noise == 'pixel' and i in expected.dropped
                    want = ('miss', 'not visible',
                            'measured disparity below min_disparity_px (pixel noise)')
                assert (values['result'], values['reason'], values['detail']) == want, values
                seen.add(want[:2])
                if values['result'] == 'hit':
                    assert status.level == b'\x00'
                # picture_pose: the believed base pose of the same stamp.
                assert h.wait_until(executor, probe, lambda: len(rec.poses) > k)
                pose = rec.poses[k]
                assert pose.header.stamp == believed.header.stamp
                assert pose.header.frame_id == 'map' and pose.pose.pose == believed.pose
                assert not any(pose.pose.covariance)  # pose_stddev 0, no covariance received
            # The sequence went through every outcome and had clutter.
            assert {('hit', ''), ('miss', 'not visible'), ('miss', 'dropout')} <= seen, seen
            assert n_clutter_seen > 0
            # No per-target topics in this mode.
            assert not probe.get_publishers_info_by_topic('/targets/a/measurement')
            assert not probe.get_publishers_info_by_topic('/targets/a/miss')


# --- rate_hz and clutter ---------------------------------------------------------------------
def test_rate_pictures_arrive_at_the_rate_with_poisson_clutter(small_mission):
    """200 pictures at 80 Hz, nothing in view, clutter_rate 2: counts, positions, streams."""
    mission = load_mission(small_mission)
    seed, rate, clutter, n = 11, 80.0, 2.0, 200
    camera = Camera(mission, seed)
    view = ((-8.0, 0.0), math.pi)  # both targets behind the rig: only clutter is seen
    with h.fresh_context() as ctx:
        sensor = sensor_node(ctx, small_mission, seed=seed, clutter_rate=clutter,
                             rate_hz=rate)
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe, depth=n + 50)
        poses = []

        def publish_pose():
            msg = pose2d_to_pose_stamped(list(view[0]), view[1], probe.get_clock().now().to_msg(),
                                         'map')
            poses.append(msg)
            rec.pose_pub.publish(msg)

        with h.spinning(ctx, sensor, probe) as executor:
            rec.matched(executor, true_pose=False)
            timer = probe.create_timer(1.0 / 200.0, publish_pose)
            assert h.wait_until(executor, probe, lambda: len(rec.clouds) >= n, timeout=20.0), \
                len(rec.clouds)
            timer.cancel()
            # No new pose: no new picture (a picture per pose at most).
            h.spin_for(executor, probe, 0.2)
            settled = len(rec.clouds)
            h.spin_for(executor, probe, 0.3)
            assert len(rec.clouds) == settled
            # rate_hz 0 at run time: poses again, but pictures on request only.
            assert sensor.set_parameters([Parameter('rate_hz', value=0.0)])[0].successful
            sent_before = len(poses)
            timer.reset()
            h.spin_for(executor, probe, 0.3)
            timer.cancel()
            assert len(rec.clouds) == settled and len(poses) > sent_before + 10
        assert not rec.results(), 'rate pictures publish no stereo_sensor status'
        span = rec.arrivals[n - 1] - rec.arrivals[0]
        measured = (n - 1) / span
        assert 0.5 * rate < measured < 1.1 * rate, measured  # loose: a loaded host is late
        # Every picture is simulate_picture from its pose, in order: the clutter stream only.
        sent = {stamp_to_seconds(p.header.stamp): p for p in poses}
        counts = []
        for cloud, pose in zip(rec.clouds, rec.poses):
            assert pose.header.stamp == cloud.header.stamp
            believed = sent[stamp_to_seconds(cloud.header.stamp)]
            rig = rig_of(believed)
            expected = camera.picture(rig, rig, 'gaussian', 0.0, clutter)
            assert_same_picture(cloud, expected, believed.header.stamp, 'stereo_camera')
            assert not expected.detected
            counts.append(len(expected.labels))
        counts = np.array(counts[:n])
        # Poisson(2): mean within 4 standard errors, variance (its SE ~ 0.22) within 1.
        assert abs(counts.mean() - clutter) < 4.0 * math.sqrt(clutter / n), counts.mean()
        assert abs(counts.var(ddof=1) - clutter) < 1.0, counts.var(ddof=1)
        # Clutter lies where the camera can measure: in the image, in the FOV, d >= d_min.
        det = np.concatenate([cloud_to_detections(c) for c in rec.clouds])
        intr = camera.intrinsics
        u_l, v, u_r = det[:, 0] - intr.cx_left, det[:, 1], det[:, 2] - intr.cx_right
        disparity = u_l - u_r
        assert np.all(disparity >= camera.stereo.d_min * (1 - 1e-9))
        assert np.all((v >= 0.0) & (v <= intr.height))
        lateral = 0.5 * (u_l + u_r) / intr.focal_px  # X / Z
        assert np.all(np.abs(lateral) <= math.tan(camera.stereo.half_fov) + 1e-9)


# --- empty pictures, errors, camera_info, parameters -----------------------------------------
def test_empty_picture_status_keys_and_camera_info(small_mission, refused):
    mission = load_mission(small_mission)
    with h.fresh_context() as ctx:
        sensor = sensor_node(ctx, small_mission, camera_frame='cam_x')
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)
        with h.spinning(ctx, sensor, probe) as executor:
            # camera_info as a camera driver's subscriber takes it (best effort), and as a
            # late subscriber that wants the last one (latched) further down.
            infos = {'left': [], 'right': []}
            topics = {'left': interface.LEFT_CAMERA_INFO_TOPIC,
                      'right': interface.RIGHT_CAMERA_INFO_TOPIC}
            for side, topic in topics.items():
                probe.create_subscription(CameraInfo, topic, infos[side].append,
                                          interface.CAMERA_INFO_QOS)
            rec.matched(executor, true_pose=False)
            # No pose yet, an unknown target: errors, with the two keys empty, no picture.
            for name, reason in [('a', 'no robot pose'), ('zz', 'unknown target')]:
                _, values = rec.observe(executor, name)
                assert list(values) == KEYS + ['detections', 'clutter']
                assert (values['result'], values['reason']) == ('error', reason)
                assert (values['stamp'], values['detections'], values['clutter']) == \
                    ('', '', '')
            # Nothing in view, no clutter: the empty picture is published all the same.
            believed, _ = rec.stand(executor, ((-8.0, 0.0), math.pi), 3.5, true_pose=False)
            _, values = rec.observe(executor, 'b')
            assert (values['result'], values['reason'], values['detail']) == \
                ('miss', 'not visible', '')
            assert (values['detections'], values['clutter']) == ('0', '0')
            assert h.wait_until(executor, probe, lambda: rec.clouds)
            [cloud] = rec.clouds
            assert cloud.width == 0 and cloud_to_detections(cloud).shape == (0, 3)
            assert cloud.header.stamp == believed.header.stamp
            assert cloud.header.frame_id == 'cam_x'
            # One camera_info per camera and picture; a late latched subscriber gets them.
            late = {'left': [], 'right': []}
            for side, topic in topics.items():
                probe.create_subscription(CameraInfo, topic, late[side].append,
                                          interface.latched())
            assert h.wait_until(executor, probe, lambda: all(
                len(infos[s]) == 1 and len(late[s]) == 1 for s in topics))
            for msg in [m for side in topics for m in infos[side] + late[side]]:
                assert msg.header.stamp == believed.header.stamp
                assert msg.header.frame_id == 'cam_x'
            left, right = infos['left'][0], infos['right'][0]
            assert (left.width, left.height) == (right.width, right.height)
            intr = StereoIntrinsics.from_projections(left.p, right.p, left.width, left.height)
            s = mission.sensor
            assert intr.mismatch(s) == ''
            # f from the FOV, c_x = W / 2, c_y = H / 2 (H = 3 W / 4); b = -P_R[3] / f: the
            # division may differ from the mission's b in the last bit.
            W = s.image_width_px
            focal = 0.5 * W / math.tan(0.5 * s.fov_rad)
            np.testing.assert_allclose(
                [intr.focal_px, intr.cx_left, intr.cx_right, intr.cy, intr.baseline_m],
                [focal, W / 2, W / 2, 0.375 * W, s.baseline_m], rtol=1e-12)
            assert (intr.width, intr.height) == (int(W), int(0.75 * W))
            # Parameters: bounds and read-only.
            for name, value in [('clutter_rate', -0.5), ('clutter_rate', 101.0),
                                ('clutter_rate', math.nan), ('rate_hz', -1.0),
                                ('rate_hz', 100.5), ('report_all', False),
                                ('camera_frame', 'other')]:
                refused(sensor, name, value)
            assert sensor.set_parameters([Parameter('clutter_rate', value=3.0)])[0].successful
    with h.fresh_context() as ctx:
        with pytest.raises(InvalidParameterValueException, match='camera_frame'):
            sensor_node(ctx, small_mission, camera_frame=' ')


def test_without_report_all_rate_hz_warns_and_nothing_else_changes(small_mission):
    with h.fresh_context() as ctx:
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=small_mission), Parameter('rate_hz', value=5.0),
            Parameter('fresh_pose_timeout_s', value=0.05)])
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)
        with h.spinning(ctx, sensor, probe) as executor:
            rec.matched(executor, true_pose=False)
            # The start status was published before the probe matched: set it again.
            assert sensor.set_parameters([Parameter('rate_hz', value=7.0)])[0].successful
            assert h.wait_until(executor, probe, lambda: probe.named('stereo_sensor/config'))
            status, values = probe.named('stereo_sensor/config')[-1]
            assert status.level == b'\x01' and 'rate_hz 7.0 is ignored' in status.message
            assert values == {'rate_hz': '7.0'}
            rec.stand(executor, VIEWS[0], 2.0, true_pose=False)
            _, values = rec.observe(executor, 'a')
            assert list(values) == KEYS and values['result'] == 'hit', values
            h.spin_for(executor, probe, 0.3)
            assert not rec.clouds and len(rec.results()) == 1  # no timer pictures
            assert not probe.get_publishers_info_by_topic('/' + interface.DETECTIONS_TOPIC)


# --- the state file ------------------------------------------------------------------------
def test_state_file_restart_republishes_the_pictures_and_continues_the_streams(
        small_mission, tmp_path):
    mission = load_mission(small_mission)
    seed, clutter = 2, 1.0
    state = str(tmp_path / 'sensor.json')
    camera = Camera(mission, seed)
    params = {'seed': seed, 'clutter_rate': clutter, 'state_file': state}
    views = [VIEWS[0], VIEWS[3], VIEWS[4], VIEWS[1]]
    with h.fresh_context() as ctx:
        first = sensor_node(ctx, small_mission, **params)
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)
        with h.spinning(ctx, first, probe) as executor:
            rec.matched(executor, true_pose=False)
            for k, view in enumerate(views[:3]):
                rec.stand(executor, view, 20.0 + k, true_pose=False)
                rec.observe(executor, 'a')
            assert h.wait_until(executor, probe, lambda: len(rec.clouds) == 3)
        before = [(c.header.stamp, cloud_to_detections(c)) for c in rec.clouds]
        before_poses = [p.pose.pose for p in rec.poses]
        expected = [camera.picture(*(2 * (rig_of(pose2d_to_pose_stamped(*v)),)),
                                   'gaussian', 0.0, clutter) for v in views]
        for (stamp, det), exp in zip(before, expected):
            np.testing.assert_array_equal(det, exp.detections)
        payload = read_state(state, 'stereo_sensor', mission.sha256)
        assert len(payload['pictures']) == 3 and payload['observations'] == 3

    with h.fresh_context() as ctx:
        second = sensor_node(ctx, small_mission, **params)
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)  # subscribes after the restart: the kept history
        with h.spinning(ctx, second, probe) as executor:
            rec.matched(executor, true_pose=False)
            assert h.wait_until(executor, probe, lambda: len(rec.clouds) == 3 and
                                len(rec.poses) == 3)
            for cloud, (stamp, det) in zip(rec.clouds, before):
                assert cloud.header.stamp == stamp and cloud.header.frame_id == 'stereo_camera'
                np.testing.assert_array_equal(cloud_to_detections(cloud), det)
            assert [p.pose.pose for p in rec.poses] == before_poses
            # The streams (clutter's included) and the count go on where they stopped.
            believed, _ = rec.stand(executor, views[3], 30.0, true_pose=False)
            _, values = rec.observe(executor, 'a')
            assert values['observation'] == '4'
            assert h.wait_until(executor, probe, lambda: len(rec.clouds) == 4)
            assert_same_picture(rec.clouds[3], expected[3], believed.header.stamp,
                                'stereo_camera')


@pytest.mark.parametrize('case', ['bad_detection', 'other_mode'])
def test_a_malformed_state_file_is_refused_and_the_camera_starts_fresh(
        small_mission, tmp_path, case):
    mission = load_mission(small_mission)
    state = tmp_path / 'sensor.json'
    with h.fresh_context() as ctx:  # a good file first: two pictures
        node = sensor_node(ctx, small_mission, seed=3, clutter_rate=2.0, state_file=str(state))
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)
        with h.spinning(ctx, node, probe) as executor:
            rec.matched(executor, true_pose=False)
            for k in range(2):
                rec.stand(executor, VIEWS[0], 1.0 + k, true_pose=False)
                rec.observe(executor, 'a')
    payload = read_state(state, 'stereo_sensor', mission.sha256)
    assert len(payload['pictures']) == 2
    if case == 'bad_detection':
        payload['pictures'][1][2] = [[1.0, 2.0]]  # a detection of two numbers
        write_state(state, 'stereo_sensor', mission.sha256, payload)
    report_all = case == 'bad_detection'  # other_mode: pictures a per-target node cannot send
    camera = Camera(mission, 3)
    with h.fresh_context() as ctx:
        node = sensor_node(ctx, small_mission, seed=3, clutter_rate=2.0, state_file=str(state),
                           report_all=report_all)
        probe = h.make_probe(ctx, latched_goal=False)
        rec = Recorder(ctx, probe)
        with h.spinning(ctx, node, probe) as executor:
            rec.matched(executor, true_pose=False)
            believed, _ = rec.stand(executor, VIEWS[0], 5.0, true_pose=False)
            _, values = rec.observe(executor, 'a')
            assert values['observation'] == '1', values  # fresh count
            if report_all:  # fresh streams, nothing sent again
                rig = rig_of(believed)
                assert h.wait_until(executor, probe, lambda: rec.clouds)
                h.spin_for(executor, probe, 0.2)
                [cloud] = rec.clouds
                assert_same_picture(cloud, camera.picture(rig, rig, 'gaussian', 0.0, 2.0),
                                    believed.header.stamp, 'stereo_camera')
            else:
                assert values['result'] == 'hit' and not rec.clouds
