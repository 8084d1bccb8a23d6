"""
The files a robot user meets beside the code: presets, node parameters, the RViz config.

Mission presets (``config/*.yaml``) and the nodes' ROS 2 parameter files
(``config/params/*.yaml``) are kept apart: ``activeloc config list`` lists only missions,
and a parameter file given as a mission is refused by name. ``config/activeloc.rviz`` names
only the package's topics, each with its publisher's QoS, in the fixed frame ``map``.
setup.py installs every file of ``config/``, and package.xml and setup.py name the same
(non-)maintainer. The references are the files themselves, read with plain PyYAML and
ElementTree, and ``nodes/interface.py``.
"""

import math
import pathlib
import re
import sys
import xml.etree.ElementTree as ElementTree

from activeloc_ros import cli
from activeloc_ros.mission import config
from activeloc_ros.mission import presets
from activeloc_ros.mission.config import MissionError
import mission_harness as h
import pytest
import yaml

REPO = h.REPO_ROOT
CONFIG = REPO / 'config'
PRESET_FILES = sorted(CONFIG.glob('*.yaml'))
PARAM_FILES = sorted((CONFIG / 'params').glob('*.yaml'))
RVIZ_FILE = CONFIG / 'activeloc.rviz'


def _read(path):
    return yaml.safe_load(pathlib.Path(path).read_text(encoding='utf-8'))


# --- presets and parameter files -------------------------------------------------------------
def test_the_config_folder_holds_missions_and_the_params_folder_parameter_files():
    assert PRESET_FILES and PARAM_FILES
    for path in PRESET_FILES:
        data = _read(path)
        assert 'ros__parameters' not in yaml.safe_dump(data), path
        assert presets.ros_parameter_sections(data) == []
    for path in PARAM_FILES:
        data = _read(path)
        assert all('ros__parameters' in section for section in data.values()), path


def test_config_list_lists_every_mission_and_nothing_else(capsys):
    assert cli.main(['config', 'list']) == 0
    listed = {line.split()[0]: line.split()[1] for line in capsys.readouterr().out.splitlines()}
    assert set(listed) == {p.stem for p in PRESET_FILES}
    for name, path in listed.items():
        assert pathlib.Path(path).resolve() == (CONFIG / f'{name}.yaml').resolve()
        assert config.load_mission(name).name  # each one is a valid mission


@pytest.mark.parametrize('path', PARAM_FILES, ids=lambda p: p.name)
def test_a_parameter_file_given_as_a_mission_is_refused_by_name(path, capsys):
    with pytest.raises(MissionError) as info:
        config.load_mission(str(path))
    message = str(info.value)
    assert message.startswith(f'{path}: is a ROS 2 parameter file')
    assert '--params-file' in message and 'unknown key' not in message
    for node in _read(path):
        assert node in message  # the sections found are named
    assert cli.main(['config', 'show', str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    assert captured.err == f'error: {message}\n'


@pytest.mark.ros  # `activeloc sim` imports rclpy (it refuses before rclpy.init)
def test_sim_refuses_a_parameter_file_before_starting(capsys):
    path = PARAM_FILES[0]
    assert cli.main(['sim', str(path), '--quiet']) == 2
    err = capsys.readouterr().err
    assert err.startswith(f'error: {path}: is a ROS 2 parameter file'), err
    assert 'unknown key' not in err


@pytest.mark.parametrize('data, sections', [
    ({'robot_sim': {'ros__parameters': {'time_scale': 2.0}}}, ['robot_sim']),
    ({'/**': {'ros__parameters': {}}}, ['/**']),
    ({'/ns/kf': {'ros__parameters': None}}, ['/ns/kf']),
    ({'ns': {'kf': {'ros__parameters': {}}, 'planner': {'ros__parameters': {}}}},
     ['ns/kf', 'ns/planner']),
    ({'a': {'b': {'c': {'d': 1}}}}, []),
    ({'name': 'x', 'grid': {'rings': 3}}, []),
    ([{'ros__parameters': {}}], []),
    (None, []),
])
def test_parameter_sections_are_found_at_any_namespace_depth(data, sections):
    assert presets.ros_parameter_sections(data) == sections
    assert bool(presets.ros_parameter_file_reason(data)) == bool(sections)


def test_a_mission_with_a_parameter_section_is_refused_not_reported_as_unknown_key():
    data = h.mission_dict()
    assert config.mission_from_dict(h.mission_dict(), 'ok.yaml').name  # valid as it is
    data['kf'] = {'ros__parameters': {'gate_enabled': True}}
    with pytest.raises(MissionError, match=r'^m\.yaml: is a ROS 2 parameter file '
                                           r'\(ros__parameters under kf\)'):
        config.mission_from_dict(data, 'm.yaml')


def test_a_stale_parameter_file_among_installed_presets_is_not_listed(tmp_path, monkeypatch):
    directory = tmp_path / 'prefix' / 'share' / 'activeloc_ros' / 'config'
    directory.mkdir(parents=True)
    (directory / 'hex10.yaml').write_bytes((CONFIG / 'hex10.yaml').read_bytes())
    (directory / 'nodes.yaml').write_bytes(PARAM_FILES[0].read_bytes())  # an old install's
    (directory / 'broken.yaml').write_text('grid: [\n', encoding='utf-8')
    monkeypatch.setattr(presets, '_source_tree_config_dir', lambda: None)
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    monkeypatch.setattr(sys, 'prefix', str(tmp_path / 'prefix'))
    monkeypatch.setattr(presets.site, 'getuserbase', lambda: str(tmp_path / 'user'))
    monkeypatch.setattr(presets, '__file__', str(tmp_path / 'pkg' / 'mission' / 'presets.py'))
    assert config.list_presets() == ['broken', 'hex10']  # broken: listed, its load says why
    with pytest.raises(MissionError, match='is a ROS 2 parameter file'):
        config.load_mission('nodes')
    with pytest.raises(MissionError, match='not valid YAML'):
        config.load_mission('broken')


# --- the RViz config -------------------------------------------------------------------------
def _displays(displays):
    """Yield every display of a display list, groups opened."""
    for display in displays:
        if display['Class'] == 'rviz_common/Group':
            yield from _displays(display['Displays'])
        else:
            yield display


@pytest.mark.ros  # interface.py holds rclpy QoS profiles
def test_rviz_config_shows_the_package_topics_with_their_qos():
    from activeloc_ros.nodes import interface
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    rviz = _read(RVIZ_FILE)
    manager = rviz['Visualization Manager']
    assert manager['Global Options']['Fixed Frame'] == interface.FRAME_ID == 'map'
    names = [t.name for t in config.load_mission('hex10').targets]
    # topic -> (display class, QoS of its publisher)
    expected = {
        interface.ROBOT_POSE_TOPIC: ('Pose', interface.ROBOT_POSE_QOS),
        interface.GOAL_POSE_TOPIC: ('Pose', interface.GOAL_POSE_QOS),
        interface.TRUE_POSE_TOPIC: ('Pose', interface.TRUE_POSE_QOS),
        interface.PLANNER_PATH_TOPIC: ('Path', interface.PLANNER_PATH_QOS),
        interface.PLANNER_MARKERS_TOPIC: ('MarkerArray', interface.PLANNER_MARKERS_QOS),
        interface.MAP_TOPIC: ('Map', interface.MAP_QOS),
        interface.ROBOT_SIM_PLAN_TOPIC: ('Path', interface.ROBOT_SIM_PLAN_QOS),
    }
    for name in names:
        expected[interface.estimate_topic(name)] = ('PoseWithCovariance',
                                                    interface.ESTIMATE_QOS)
        expected[interface.belief_topic(name)] = ('PointCloud2', interface.BELIEF_QOS)
    durability = {'Transient Local': DurabilityPolicy.TRANSIENT_LOCAL,
                  'Volatile': DurabilityPolicy.VOLATILE}
    reliability = {'Reliable': ReliabilityPolicy.RELIABLE,
                   'Best Effort': ReliabilityPolicy.BEST_EFFORT}
    seen = {}
    for display in _displays(manager['Displays']):
        if 'Topic' not in display:
            assert display['Class'] == 'rviz_default_plugins/Grid'
            continue
        topic = display['Topic']
        assert topic['Value'].startswith('/'), topic
        name = topic['Value'][1:]
        assert name in expected, f'{name} is not a topic of the package'
        assert name not in seen, f'{name} shown twice'
        kind, qos = expected[name]
        assert display['Class'] == f'rviz_default_plugins/{kind}', name
        assert durability[topic['Durability Policy']] == qos.durability, name
        assert reliability[topic['Reliability Policy']] == qos.reliability, name
        assert topic['History Policy'] == 'Keep Last'
        if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL:
            assert topic['Depth'] == qos.depth == 1, name
        seen[name] = display
    assert set(seen) == set(expected)
    for name in names:
        covariance = seen[interface.estimate_topic(name)]['Covariance']
        assert covariance['Value'] and covariance['Position']['Value']
        # 95 % ellipse, like the planner's markers: 1.0 is one sigma in RViz.
        # sqrt(chi2_2(0.95)) = sqrt(-2 ln 0.05)
        scale = math.sqrt(-2.0 * math.log(0.05))
        assert covariance['Position']['Scale'] == pytest.approx(scale, abs=1e-4)
    for shown in (interface.PLANNER_MARKERS_TOPIC, interface.PLANNER_PATH_TOPIC,
                  interface.ROBOT_POSE_TOPIC, interface.GOAL_POSE_TOPIC):
        assert seen[shown]['Enabled'] is True, shown


# --- installation and metadata ---------------------------------------------------------------
def _setup_distribution():
    import setuptools  # noqa: F401  (provides distutils on Python >= 3.12)
    from distutils.core import run_setup
    return run_setup(str(REPO / 'setup.py'), stop_after='init')


def test_setup_installs_every_config_file_where_the_loaders_look(monkeypatch):
    monkeypatch.chdir(REPO)
    dist = _setup_distribution()
    installed = {pathlib.PurePosixPath(dest) / pathlib.PurePosixPath(src).name
                 for dest, sources in dist.data_files for src in sources}
    files = [p for p in CONFIG.rglob('*') if p.is_file() and not p.name.startswith('.')]
    assert RVIZ_FILE in files and set(PARAM_FILES) <= set(files)
    for path in files:
        relative = path.relative_to(REPO).as_posix()
        assert pathlib.PurePosixPath('share/activeloc_ros') / relative in installed, relative
    # The packaging check of CI looks for the same files after `pip install .`.
    ci = (REPO / '.ci' / 'run').read_text(encoding='utf-8')
    for needle in ('config/*.yaml', 'config/params/*.yaml', 'config/activeloc.rviz'):
        assert needle in ci, needle


def test_package_xml_and_setup_say_the_same_unmaintained_contact(monkeypatch):
    monkeypatch.chdir(REPO)
    dist = _setup_distribution()
    [maintainer] = ElementTree.parse(REPO / 'package.xml').getroot().findall('maintainer')
    assert maintainer.text == dist.get_maintainer() == 'unmaintained'
    assert maintainer.get('email') == dist.get_maintainer_email()
    # RFC 2606: .invalid can never resolve, so nobody mistakes it for a real address.
    assert maintainer.get('email').endswith('.invalid')


# --- the parameter file against the nodes ----------------------------------------------------
_COMMENTED_PARAMETER = re.compile(r'^    # ([a-z_]+): ', re.MULTILINE)


@pytest.mark.ros
@pytest.mark.parametrize('path', PARAM_FILES, ids=lambda p: p.name)
def test_every_parameter_in_a_parameter_file_is_declared_and_loads(path, context):
    """
    Each section's keys (set or commented out) are parameters its node declares.

    The values set are the nodes' defaults (the file documents them, so it cannot go stale
    when a default changes), and the node started with the file has them.
    """
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    from activeloc_ros.nodes.robot_sim_node import RobotSimNode
    from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
    from rclpy.parameter import Parameter
    classes = {'robot_sim': RobotSimNode, 'stereo_sensor': StereoSensorNode,
               'kf': KalmanFilterNode, 'planner': PlannerNode}
    text = path.read_text(encoding='utf-8')
    settings = yaml.safe_load(text)
    # The commented-out keys of each section: the text between its header and the next.
    headers = [(m.start(), m.group(1)) for m in re.finditer(r'^([a-z_]+):$', text, re.M)]
    bounds = [start for start, _ in headers[1:]] + [len(text)]
    commented = {name: set(_COMMENTED_PARAMETER.findall(text[start:end]))
                 for (start, name), end in zip(headers, bounds)}
    assert set(settings) == set(commented) and set(settings) <= set(classes)
    for section, body in settings.items():
        # No autostart here: configuring the planner would solve hex10 (minutes).
        overrides = [Parameter('autostart', value=False)] if section == 'planner' else []
        with_file = classes[section](
            context=context, cli_args=['--ros-args', '--params-file', str(path)],
            parameter_overrides=overrides)
        try:
            defaults = classes[section](context=context, parameter_overrides=overrides)
        except BaseException:
            with_file.destroy_node()
            raise
        try:
            for name, value in body['ros__parameters'].items():
                assert with_file.has_parameter(name), f'{section}: {name} is not declared'
                assert with_file.get_parameter(name).value == value, (section, name)
                assert defaults.get_parameter(name).value == value, (
                    f'{section}: {name}: the file says {value!r}, the default is '
                    f'{defaults.get_parameter(name).value!r}')
            for name in commented[section]:
                assert with_file.has_parameter(name), f'{section}: # {name} is not declared'
        finally:
            with_file.destroy_node()
            defaults.destroy_node()
