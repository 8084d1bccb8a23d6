"""
The kf node's picture input (``stereo/detections``, ``nodes/kf_pictures.py``).

A probe publishes pictures (detection clouds of image pixels), their robot poses,
observe_target and camera_info over real DDS to a kf node; the kf's estimates and its
``kf``, ``kf/picture`` and ``kf/camera_info`` statuses are compared with independent
computations: the pixels of a target are projected by hand from the geometry (module
``stereo``'s frame convention), and the estimates must equal the stereo front end
(:class:`~activeloc_ros.perception.frontend.StereoFrontEnd`) applied to fresh beliefs built
as the kf builds them, on the same inputs. Each test runs in a fresh rclpy Context
(``mission_harness.fresh_context``) and waits on futures with deadlines.
"""

import math

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import camera_info_message, detections_to_cloud
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from activeloc_ros.nodes.pose_input import picture_pose_message
from activeloc_ros.perception.frontend import StereoFrontEnd
from activeloc_ros.perception.stereo_detections import StereoIntrinsics
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from kf_bench import decoded, KfBench, reference_beliefs, rig_pose, tight_mission
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField
from std_msgs.msg import String

pytestmark = pytest.mark.ros

TRUTH_A = (1.0, -1.0)  # target a's true position in the small mission
CLUTTER_POINT = (15.0, -8.0)  # in view of rig a, 15 m and more from every belief


def pixels(sensor, point, centre, heading, cx=None):
    """
    Return the image detection (u_L, v, u_R) of a world point, computed by hand.

    Camera frame (module stereo): Z along the heading, X to its right; u = f (X +- b/2) / Z
    plus the principal point column (W / 2 unless given), v the middle row.
    """
    f = 0.5 * sensor.image_width_px / math.tan(0.5 * sensor.fov_rad)
    dx, dy = point[0] - centre[0], point[1] - centre[1]
    X = dx * math.sin(heading) - dy * math.cos(heading)
    Z = dx * math.cos(heading) + dy * math.sin(heading)
    cx = 0.5 * sensor.image_width_px if cx is None else cx
    v = 0.5 * round(0.75 * sensor.image_width_px)
    b = sensor.baseline_m
    return [f * (X + b / 2) / Z + cx, v, f * (X - b / 2) / Z + cx]


class PictureBench(KfBench):
    """KfBench plus publishers of pictures, picture poses, observe_target and camera_info."""

    def __init__(self, ctx, mission_path, kf_params=()):
        super().__init__(ctx, mission_path, kf_params)
        self.mission_path = mission_path
        self.mission = load_mission(mission_path)
        probe = self.probe
        self.det_pub = probe.create_publisher(PointCloud2, interface.DETECTIONS_TOPIC,
                                              interface.DETECTIONS_QOS)
        self.picture_pose_pub = probe.create_publisher(
            PoseWithCovarianceStamped, interface.STEREO_PICTURE_POSE_TOPIC,
            interface.PICTURE_POSE_QOS)
        self.observe_pub = probe.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                                  interface.OBSERVE_TARGET_QOS)
        self.camera_pubs = [probe.create_publisher(CameraInfo, topic, interface.reliable(5))
                            for topic in (interface.LEFT_CAMERA_INFO_TOPIC,
                                          interface.RIGHT_CAMERA_INFO_TOPIC)]

    def ready(self, executor):
        super().ready(executor)
        assert h.wait_until(executor, self.probe, lambda: all(
            p.get_subscription_count() >= 1 for p in (self.det_pub, self.picture_pose_pub,
                                                      self.observe_pub)))

    def pictures(self):
        return self.probe.named('kf/picture')

    def send_picture(self, executor, detections, target='a', centre=None, heading=None,
                     stamp=None, frame='stereo_camera', msg=None):
        """Publish the robot pose, then the picture of its stamp; return its kf/picture."""
        if stamp is None:
            stamp = self.stamp()
            self.publish_pose(executor, rig_pose(target, stamp, centre, heading))
        if msg is None:
            msg = detections_to_cloud(detections, stamp, frame)
        return self.publish_picture(executor, msg), msg

    def publish_picture(self, executor, msg):
        count = len(self.pictures())
        self.det_pub.publish(msg)
        assert h.wait_until(executor, self.probe, lambda: len(self.pictures()) > count), \
            'no kf/picture status'
        return self.pictures()[-1]

    def reference(self, detections, target='a', centre=None, heading=None, requested=None,
                  intrinsics=None, clutter_rate=1.0, association='jpda'):
        """Return (beliefs, report): the front end on fresh beliefs, the kf's pose decoded."""
        beliefs = reference_beliefs(self.mission_path)
        centre, heading = decoded(rig_pose(target, h.now_stamp(self.kf), centre, heading))
        frontend = StereoFrontEnd(self.mission.sensor, intrinsics, clutter_rate, association,
                                  0.999, 0.0)
        report = frontend.process(list(beliefs.values()), np.asarray(detections, dtype=float),
                                  centre, heading, None, requested)
        return beliefs, report


def _estimate_equals(bench, executor, name, belief):
    """Wait for the kf's estimate of `name` to be `belief`'s (x, P), exactly."""
    def same():
        if not bench.probe.estimates[name]:
            return False
        x, P = h.estimate_of(bench.probe.estimates[name][-1])
        return np.array_equal(x, belief.x) and np.array_equal(P, belief.P)
    assert h.wait_until(executor, bench.probe, same), (
        name, h.estimate_of(bench.probe.estimates[name][-1]), belief.x, belief.P)


@pytest.fixture(params=['search', 'filter'])
def mission_path(request, tmp_path):
    """Return the small mission: wide priors (sample beliefs) or tight ones (filters)."""
    if request.param == 'search':
        return h.write_mission(tmp_path)
    return tight_mission(tmp_path)


def test_a_picture_fuses_its_target_and_labels_clutter(mission_path):
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, mission_path)
        sensor = bench.mission.sensor
        centre, heading = (-10.0, 0.0), 0.0
        detections = [pixels(sensor, CLUTTER_POINT, centre, heading),
                      pixels(sensor, TRUTH_A, centre, heading),
                      [500.0, 300.0, 500.0]]  # disparity 0: cannot be triangulated
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            prior = bench.kf.filters['a'].x.copy()
            count = len(bench.statuses('a'))
            (status, values), _ = bench.send_picture(executor, detections)
            assert status.level == DiagnosticStatus.OK and status.message == 'processed'
            beliefs, report = bench.reference(detections)
            assert values['labels'] == '0:clutter,1:a,2:invalid', values
            assert (values['detections'], values['associated'], values['clutter'],
                    values['invalid'], values['fallbacks']) == ('3', '1', '1', '1', '0')
            in_view = [bench.mission.targets[t.index].name for t in report.targets]
            assert 'a' in in_view and values['in_view'] == ','.join(in_view)
            assert (values['association'], values['clutter_rate'], values['requested']) == (
                'jpda', '1', '')
            # Target a's kf status says fused, and the estimate moved towards the truth.
            assert h.wait_until(executor, bench.probe, lambda: len(bench.statuses('a')) > count)
            kf_status = bench.statuses('a')[-1]
            assert (kf_status['result'], kf_status['fused']) == ('fused', '1'), kf_status
            x = bench.kf.filters['a'].x
            assert np.linalg.norm(x - TRUTH_A) < np.linalg.norm(prior - TRUTH_A)
            # Exactly the front end's update of fresh beliefs on the same inputs.
            for name, belief in beliefs.items():
                _estimate_equals(bench, executor, name, belief)
            assert bench.kf.fused_counts['a'] == 1


def test_an_empty_picture_towards_a_target_is_a_miss(tmp_path):
    """The pose comes from stereo/picture_pose alone (no robot_pose): a negative event."""
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, h.write_mission(tmp_path))
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            stamp = bench.stamp()
            base = rig_pose('a', stamp)
            bench.picture_pose_pub.publish(picture_pose_message(base.pose, np.zeros((3, 3)),
                                                                stamp))
            status, values = bench.publish_picture(
                executor, detections_to_cloud(np.zeros((0, 3)), stamp, 'stereo_camera'))
            assert status.level == DiagnosticStatus.OK, values
            assert (values['detections'], values['labels']) == ('0', '')
            assert 'a' in values['in_view'].split(',')
            assert h.wait_until(executor, bench.probe, lambda: bench.statuses('a'))
            assert (bench.statuses('a')[-1]['result'], bench.statuses('a')[-1]['negative']) \
                == ('negative', '1')
            beliefs, _ = bench.reference(np.zeros((0, 3)))
            _estimate_equals(bench, executor, 'a', beliefs['a'])


def _cloud_without_u_r(stamp):
    msg = detections_to_cloud([[600.0, 300.0, 590.0]], stamp, 'stereo_camera')
    msg.fields = [PointField(name=n, offset=8 * k, datatype=PointField.FLOAT64, count=1)
                  for k, n in enumerate(('u_l', 'v', 'z'))]
    return msg


def test_refused_pictures_leave_the_beliefs_unchanged(tmp_path):
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, h.write_mission(tmp_path))
        sensor = bench.mission.sensor
        good = [pixels(sensor, TRUTH_A, (-10.0, 0.0), 0.0)]
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            published = len(bench.probe.estimates['a'])
            before = bench.kf.filters['a'].cloud()[0].copy()
            cases = [
                ('frame_id', "got 'map'", {'frame': 'map'}),
                ('cloud', "field 'u_r' is missing", {'cloud': _cloud_without_u_r}),
                ('stamp', 'in the future', {'stamp': h.now_stamp(bench.kf, 60.0)}),
                ('stamp', 'stamp is zero', {'stamp': Time()}),
            ]
            for category, words, change in cases:
                stamp = change.get('stamp')
                if stamp is None:
                    stamp = bench.stamp()
                    bench.publish_pose(executor, rig_pose('a', stamp))
                msg = change['cloud'](stamp) if 'cloud' in change else \
                    detections_to_cloud(good, stamp, change.get('frame', 'stereo_camera'))
                status, values = bench.publish_picture(executor, msg)
                assert status.level == DiagnosticStatus.WARN and status.message == 'refused'
                assert (values['result'], values['category']) == ('refused', category), values
                assert words in values['reason'], values
                np.testing.assert_array_equal(bench.kf.filters['a'].cloud()[0], before)
            # No robot_pose near its stamp (the nearest 0.5 s later): refused once it has
            # waited POSE_WAIT_S for its picture_pose.
            stamp = bench.stamp()
            later = h.now_stamp(bench.kf, -49.0)
            bench.publish_pose(executor, rig_pose('a', later))
            status, values = bench.publish_picture(
                executor, detections_to_cloud(good, stamp, 'stereo_camera'))
            assert values['category'] == 'pose' and 'no robot_pose within' in \
                values['reason'], values
            assert not bench.statuses('a') and len(bench.probe.estimates['a']) == published
            np.testing.assert_array_equal(bench.kf.filters['a'].cloud()[0], before)
            assert bench.kf.pictures.refused == len(cases) + 1
            # The node keeps working: a good picture is fused.
            (status, values), _ = bench.send_picture(executor, good)
            assert values['result'] == 'processed' and values['labels'] == '0:a', values
            # A picture older than the last one processed is refused.
            old = h.now_stamp(bench.kf, -80.0)
            bench.publish_pose(executor, rig_pose('a', old))
            status, values = bench.publish_picture(
                executor, detections_to_cloud(good, old, 'stereo_camera'))
            assert values['category'] == 'stamp' and 'older than the last picture' in \
                values['reason'], values


def _send_cameras(bench, executor, intrinsics, result, P=None):
    """
    Publish a left/right pair (at 100 Hz, as a camera does) until kf/camera_info says result.

    Return that status: (status, values).
    """
    pair = intrinsics.projection_matrices() if P is None else P
    width, height = intrinsics.width, intrinsics.height
    count = len(bench.probe.named('kf/camera_info'))

    def said():
        for pub, matrix in zip(bench.camera_pubs, pair):
            pub.publish(camera_info_message(matrix, width, height, frame_id='stereo_camera'))
        return any(v['result'] == result for _, v in bench.probe.named('kf/camera_info')[count:])
    assert h.wait_until(executor, bench.probe, said, timeout=5.0), f'no kf/camera_info {result}'
    return next((s, v) for s, v in bench.probe.named('kf/camera_info')[count:]
                if v['result'] == result)


def test_camera_info_intrinsics(tmp_path):
    """No camera_info yet, a refused one, a pair in use, and one unlike the mission's."""
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, h.write_mission(tmp_path), kf_params=[
            Parameter('intrinsics_source', value='camera_info')])
        sensor = bench.mission.sensor
        mission_intrinsics = StereoIntrinsics.from_sensor(sensor)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            assert h.wait_until(executor, bench.probe, lambda: all(
                p.get_subscription_count() >= 1 for p in bench.camera_pubs))
            truth_px = [pixels(sensor, TRUTH_A, (-10.0, 0.0), 0.0, cx=400.0)]
            (status, values), _ = bench.send_picture(executor, truth_px)
            assert (values['category'], status.level) == ('camera_info', DiagnosticStatus.WARN)
            assert 'no valid camera_info' in values['reason']
            assert not bench.statuses('a') and len(bench.probe.estimates['a']) == 1
            # A right camera with P[3] = 0 (no baseline): refused, nothing in use.
            P_left, P_right = mission_intrinsics.projection_matrices()
            status, values = _send_cameras(bench, executor, mission_intrinsics, 'refused',
                                           P=(P_left, P_right[:3] + [0.0] + P_right[4:]))
            assert (status.level, values['result']) == (DiagnosticStatus.WARN, 'refused')
            assert 'baseline' in values['reason'] and values['in_use'] == 'none', values
            assert bench.kf.pictures.intrinsics is None
            # Principal points at 400 px (the mission's model has W / 2): agrees with the
            # mission (f, b, W), used for the pictures.
            shifted = StereoIntrinsics(mission_intrinsics.focal_px, 400.0, 400.0,
                                       mission_intrinsics.cy, sensor.baseline_m,
                                       mission_intrinsics.width, mission_intrinsics.height)
            status, values = _send_cameras(bench, executor, shifted, 'received')
            assert (status.level, values['result'], values['mismatch']) == (
                DiagnosticStatus.OK, 'received', ''), values
            # What the kf must use: the pair as CameraInfo carries it (b = -P_R[3] / f).
            shifted = StereoIntrinsics.from_projections(*shifted.projection_matrices(),
                                                        shifted.width, shifted.height)
            assert float(values['cx_left']) == 400.0 and bench.kf.pictures.intrinsics == shifted
            (status, values), _ = bench.send_picture(executor, truth_px)
            assert values['labels'] == '0:a', values
            beliefs, _ = bench.reference(truth_px, intrinsics=shifted)
            _estimate_equals(bench, executor, 'a', beliefs['a'])
            # A focal length unlike the mission's: in use, with a warning naming it.
            longer = StereoIntrinsics(1.5 * shifted.focal_px, 400.0, 400.0, shifted.cy,
                                      shifted.baseline_m, shifted.width, shifted.height)
            status, values = _send_cameras(bench, executor, longer, 'mismatch')
            assert (status.level, values['result']) == (DiagnosticStatus.WARN, 'mismatch')
            assert 'focal length' in values['mismatch'] and 'focal length' in values['reason']
            assert bench.kf.pictures.frontend.intrinsics == StereoIntrinsics.from_projections(
                *longer.projection_matrices(), longer.width, longer.height)


def test_a_picture_is_fused_once_also_across_a_restart(tmp_path):
    path = h.write_mission(tmp_path)
    state = str(tmp_path / 'kf_state.json')
    params = [Parameter('state_file', value=state)]
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, path, kf_params=params)
        sensor = bench.mission.sensor
        detections = [pixels(sensor, TRUTH_A, (-10.0, 0.0), 0.0)]
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            (_, values), msg = bench.send_picture(executor, detections)
            assert values['labels'] == '0:a'
            x, count = bench.kf.filters['a'].x.copy(), len(bench.probe.statuses)
            # The same picture again (a detector re-sending it): skipped, without a status.
            bench.det_pub.publish(msg)
            assert h.wait_until(executor, bench.probe, lambda: bench.kf.pictures.skipped == 1)
            h.spin_for(executor, bench.probe, 0.2)
            assert len(bench.probe.statuses) == count
            np.testing.assert_array_equal(bench.kf.filters['a'].x, x)
            # A restarted kf receives the kept picture again and skips it too.
            executor.remove_node(bench.kf)
            bench.kf.destroy_node()
            bench.kf = KalmanFilterNode(context=ctx, parameter_overrides=[
                Parameter('mission', value=path), *params])
            executor.add_node(bench.kf)
            # (The kept history holds the picture twice: both copies are skipped.)
            assert h.wait_until(executor, bench.probe, lambda: bench.kf.pictures.skipped == 2)
            assert bench.kf.fused_counts['a'] == 1
            np.testing.assert_array_equal(bench.kf.filters['a'].x, x)
            beliefs, _ = bench.reference(detections)
            np.testing.assert_array_equal(bench.kf.filters['a'].P, beliefs['a'].P)


def test_the_requested_target_gets_an_event_whatever_its_detection_probability(tmp_path):
    """Looking away from every target (P_D = 0): only the requested target is updated."""
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, h.write_mission(tmp_path))
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            away = {'centre': (-10.0, 0.0), 'heading': math.pi}
            (_, values), _ = bench.send_picture(executor, np.zeros((0, 3)), **away)
            assert values['in_view'] == '' and not bench.statuses('a'), values
            bench.observe_pub.publish(String(data='a'))
            assert h.wait_until(executor, bench.probe,
                                lambda: bench.kf.pictures.requested == 'a')
            (_, values), _ = bench.send_picture(executor, np.zeros((0, 3)), **away)
            assert (values['in_view'], values['requested']) == ('a', 'a'), values
            assert h.wait_until(executor, bench.probe, lambda: bench.statuses('a'))
            assert bench.statuses('a')[-1]['result'] == 'negative'
            _, report = bench.reference(np.zeros((0, 3)), requested=0, **away)
            assert report.outcome(0).p_detect < 1e-3  # not in view but for the request
            # Cleared once used: the next picture updates nobody.
            assert bench.kf.pictures.requested is None
            (_, values), _ = bench.send_picture(executor, np.zeros((0, 3)), **away)
            assert (values['in_view'], values['requested']) == ('', ''), values
            assert len(bench.statuses('a')) == 1


def test_picture_parameters(tmp_path, refused):
    with h.fresh_context() as ctx:
        bench = PictureBench(ctx, h.write_mission(tmp_path))
        kf = bench.kf
        assert [kf.get_parameter(n).value for n in (
            'clutter_rate', 'association', 'intrinsics_source', 'camera_frame',
            'detections_qos')] == [1.0, 'jpda', 'mission', 'stereo_camera', 'kept']
        for name, value in (('clutter_rate', -0.5), ('clutter_rate', math.inf),
                            ('association', 'nn'), ('intrinsics_source', 'camera_info'),
                            ('camera_frame', 'other'), ('detections_qos', 'reliable')):
            refused(kf, name, value)
        assert all(r.successful for r in kf.set_parameters([
            Parameter('clutter_rate', value=3.0), Parameter('association', value='gnn'),
            Parameter('gate_probability', value=0.99)]))
        frontend = kf.pictures.frontend
        assert (frontend.clutter_rate, frontend.association) == (3.0, 'gnn')
        assert frontend.gate == StereoFrontEnd(bench.mission.sensor,
                                               gate_probability=0.99).gate
        with pytest.raises(Exception, match='association'):
            KalmanFilterNode(context=ctx, parameter_overrides=[
                Parameter('mission', value=bench.mission_path),
                Parameter('association', value='nearest')])
        kf.destroy_node()
        bench.probe.destroy_node()
