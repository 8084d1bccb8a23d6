"""
Diagnostic status values are plain text (``conversions.make_status``, ``_value_text``).

Numbers of every type a node may pass (Python and numpy scalars, 0-d arrays) must come out
as a plain number that float() (int() for integers) reads back to exactly the value passed;
numpy 2 would otherwise print ``np.float64(88.875)``, which ``ros2 topic echo /diagnostics``
showed for robot_sim. The reference for each case is the value converted by Python itself,
not captured output. The last test runs a whole mission through the four nodes and reads
every status value they publish.
"""

from enum import Enum
import math
import re

from activeloc_ros.nodes import conversions as conv
from diagnostic_msgs.msg import DiagnosticStatus
from hypothesis import given, settings, strategies as st
import mission_harness as h
import numpy as np
import pytest

# A number as Python's repr/str writes one: no type name, no brackets, no quotes.
PLAIN_NUMBER = re.compile(r'-?(?:[0-9]+(?:\.[0-9]*)?(?:e[-+][0-9]+)?|inf|nan)')
ODD_TEXT = re.compile(r'np\.|numpy|array\(|dtype|float64|int64|bool_')

FLOAT_VALUES = [0.0, -0.0, 88.875, 0.1, 1.0 / 3.0, -2.5e-7, 1e300, 5e-324, 2.0 ** 60,
                math.pi, float('inf'), float('-inf'), float('nan')]
FLOAT_TYPES = [float, np.float64, np.float32, np.float16, np.longdouble]
INT_VALUES = [(int, 0), (int, -7), (int, 2 ** 70), (np.int8, -128), (np.int16, 32767),
              (np.int32, -2 ** 31), (np.int64, 2 ** 63 - 1), (np.uint8, 255),
              (np.uint16, 65535), (np.uint32, 2 ** 32 - 1), (np.uint64, 2 ** 64 - 1),
              (np.intp, 12345)]


def _text(value):
    """Return the text make_status writes for `value` (through a real DiagnosticStatus)."""
    status = conv.make_status('test', DiagnosticStatus.OK, '', [('v', value)])
    [kv] = status.values
    return kv.value


def _same_float(a, b):
    """Return True if floats a and b are the same value (NaN equals NaN, -0.0 is not 0.0)."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


# (type, value, as a 0-d array?): a Python float or int has no 0-d array of its own type.
FLOAT_CASES = [(kind, number, zero_d) for kind in FLOAT_TYPES for number in FLOAT_VALUES
               for zero_d in (False, True) if not (zero_d and kind is float)]
INT_CASES = [(kind, number, zero_d) for kind, number in INT_VALUES
             for zero_d in (False, True) if not (zero_d and kind is int)]


def _case_id(case):
    kind, number, zero_d = case
    return f'{kind.__name__}({number!r}){"-0d" if zero_d else ""}'


@pytest.mark.parametrize('case', FLOAT_CASES, ids=_case_id)
def test_floats_of_every_type_are_plain_numbers_read_back_exactly(case):
    kind, number, zero_d = case
    with np.errstate(over='ignore', under='ignore'):
        value = kind(number)  # np.float16(1e300) is inf: still a value to print
    if zero_d:
        value = np.array(value)
    text = _text(value)
    assert PLAIN_NUMBER.fullmatch(text), text
    assert _same_float(float(text), float(value)), (text, value)


@pytest.mark.parametrize('case', INT_CASES, ids=_case_id)
def test_integers_of_every_type_are_their_digits(case):
    kind, number, zero_d = case
    value = np.array(kind(number)) if zero_d else kind(number)
    text = _text(value)
    assert re.fullmatch(r'-?[0-9]+', text), text
    assert int(text) == number
    assert float(text) == float(number)  # also a plain number for a float() reader


@pytest.mark.parametrize('value, expected', [
    (True, 'true'), (False, 'false'), (np.True_, 'true'), (np.bool_(False), 'false'),
    (np.array(True), 'true'), (np.array(False), 'false'),
])
def test_booleans_are_true_or_false(value, expected):
    assert _text(value) == expected


@settings(max_examples=300, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True))
def test_any_double_round_trips(number):
    for value in (number, np.float64(number), np.array(number)):
        text = _text(value)
        assert PLAIN_NUMBER.fullmatch(text), text
        assert _same_float(float(text), number)


@settings(max_examples=300, deadline=None)
@given(st.floats(width=32, allow_nan=False))
def test_any_single_round_trips_to_its_double(number):
    value = np.float32(number)
    assert _same_float(float(_text(value)), float(value))


def test_sequences_strings_and_enums():
    class Colour(str, Enum):
        RED = 'red'

    assert _text([np.float64(1.5), np.int32(2), 'a']) == '[1.5, 2, a]'
    assert _text(np.array([[0.25, 1.0]])) == '[[0.25, 1.0]]'
    assert _text((np.True_,)) == '[true]'
    assert _text(np.str_('t0')) == 't0'
    assert _text('88.875') == '88.875'
    assert _text('') == ''
    assert _text(Colour.RED) == 'red'
    assert _text(None) == 'None'
    assert not ODD_TEXT.search(_text([np.float64(0.1), np.array(2.0), np.uint8(3)]))


def test_name_message_and_keys_are_plain_too():
    status = conv.make_status(np.str_('kf'), DiagnosticStatus.OK, np.float64(0.5),
                              [(np.int64(3), np.float32(0.25))], hardware_id=np.str_('/kf'))
    assert (status.name, status.message, status.hardware_id) == ('kf', '0.5', '/kf')
    assert conv.status_values(status) == {'3': '0.25'}


@pytest.mark.ros
def test_every_status_of_a_mission_is_plain_text(small):
    """Run the small mission; every value any node publishes is free of numpy reprs."""
    mission_path, policy = small
    with h.fresh_context() as ctx:
        probe = h.make_probe(ctx)
        nodes = h.build_nodes(ctx, mission_path, policy)
        with h.spinning(ctx, probe, *nodes) as executor:
            planner = nodes[3]
            executor.spin_until_future_complete(planner.done, timeout_sec=30.0)
            assert planner.done.done(), 'mission not complete in 30 s'
            assert h.wait_until(executor, probe, probe.complete), 'no complete status'
            statuses = list(probe.statuses)
            goals = {(g.pose.position.x, g.pose.position.y) for g in probe.goals}
    names = {s.name for s in statuses}
    assert {'planner', 'stereo_sensor', 'kf', 'robot_sim'} <= names, names
    for status in statuses:
        for kv in status.values:
            assert not ODD_TEXT.search(kv.value), (status.name, kv.key, kv.value)
    accepted = [v for s, v in probe.named('robot_sim') if v.get('event') == 'goal_accepted']
    assert accepted
    for values in accepted:
        # The goal the robot accepted, read back from its status text, is bit for bit a goal
        # the planner published (robot_sim passes numpy scalars for x and y).
        assert (float(values['x']), float(values['y'])) in goals, values
        assert math.isfinite(float(values['yaw']))
    for _, values in probe.named('kf'):
        assert float(values['trace']) > 0.0
        assert int(values['fused']) >= 0
