"""The nodes' one parameter mechanism, without rclpy: specs, checks of values and combinations.

Every node declares its parameters from one spec (a frozen dataclass of
``nodes.common.param`` fields, the checks of combinations beside it); the
on-set answer is the pure :func:`visuomotor_ros.nodes.common.refusal`, and
every node counts refusals through the one mix-in.
"""

import array
from dataclasses import fields, replace
import re

import pytest

from visuomotor_ros.interfaces import corner_refusal, pose_values_refusal
from visuomotor_ros.nodes import bridge, common, learner, servo, tracker, visualizer
from visuomotor_ros.nodes.common import (check_value, combination_refusal, live_names,
                                         PARAMETERS_REFUSED, refusal, SpecParameters)
from visuomotor_ros.nodes.poses import KinematicsParams

SPECS = {bridge.BridgeNode: bridge.BridgeParams, tracker.TrackerNode: tracker.TrackerParams,
         learner.LearnerNode: learner.LearnerParams, servo.ServoNode: servo.ServoParams,
         visualizer.VisualizerNode: visualizer.VisualizerParams}


class Change:
    """A proposed parameter change (what rclpy's ``Parameter`` offers: a name and a value)."""

    def __init__(self, name, value):
        self.name, self.value = name, value


def test_every_node_declares_one_spec_and_counts_refusals_one_way():
    for node_class, spec_class in SPECS.items():
        assert issubclass(node_class, SpecParameters), node_class.__name__
        assert all('param' in item.metadata for item in fields(spec_class)), spec_class
        values = spec_class()
        assert combination_refusal(values) == '', spec_class.__name__  # the defaults fit
        assert refusal(values, []) == '' and refusal(values, [Change('use_sim_time', 1)]) == ''
        for item in fields(spec_class):
            assert check_value(item, item.default) == '', (spec_class.__name__, item.name)
    assert PARAMETERS_REFUSED == 'parameters_refused'
    assert 'grasp_offset' in live_names(bridge.BridgeParams)
    assert 'camera_rate' not in live_names(bridge.BridgeParams)


@pytest.mark.parametrize('spec_class, changes, words', [
    (servo.ServoParams, {'workspace_min': (1.0, 0.0, 0.0), 'workspace_max': (0.5, 1.0, 1.0)},
     'workspace:'),
    (servo.ServoParams, {'workspace_min': (1.0, 0.0)}, 'workspace_min: give x, y, z'),
    (servo.ServoParams, {'mode': 'dance'}, 'one of idle, explore, servo'),
    (servo.ServoParams, {'home_pose': (1.0, 2.0)}, 'home_pose: give x, y, z, qx'),
    (bridge.BridgeParams, {'workspace_max': (0.0, 0.0, 0.0)}, 'workspace:'),
    (bridge.BridgeParams, {'grasp_offset': (0.2, 0.0, 0.0)}, '0.1 m'),
    (bridge.BridgeParams, {'left_distortion': (-0.6, 0.0, 0.0, 0.0, 0.0)}, 'not invertible'),
    (bridge.BridgeParams, {'right_distortion': (-0.23, 0.0, 0.0, 0.0, 0.0),
                           'right_focal_length': 100.0}, 'right lens'),
    (tracker.TrackerParams, {'min_area': 50000}, 'min_area'),
    (tracker.TrackerParams, {'lost_threshold': 0.95}, 'lost_threshold'),
    (tracker.TrackerParams, {'hue_tolerance': 91.0}, '[1.0, 90.0]'),
    (learner.LearnerParams, {'dh_a': (0.0, 0.0)}, 'disagree'),
    (learner.LearnerParams, {'checkpoint_period': 'often'}, 'must be a number'),
    (visualizer.VisualizerParams, {'joint_names': ('j1',)}, 'disagree'),
])
def test_refusal_checks_each_value_then_the_values_together(spec_class, changes, words):
    values = spec_class()
    reason = refusal(values, [Change(name, value) for name, value in changes.items()])
    print('%s %s: %s' % (spec_class.__name__, changes, reason))
    assert words in reason
    assert refusal(values, []) == ''  # the current values are untouched (a pure check)


def test_combinations_see_the_values_as_they_would_be_after_the_change():
    values = servo.ServoParams()
    lower = Change('workspace_min', (0.0, -0.5, 0.0))
    assert refusal(values, [lower]) == ''
    # Each corner alone is fine; together with the other current one it is not.
    inverted = replace(values, workspace_max=(0.1, 0.1, 0.1))
    assert refusal(inverted, [Change('workspace_min', (0.2, 0.0, 0.0))]).startswith('workspace:')
    assert refusal(inverted, [Change('workspace_min', (0.0, 0.0, 0.0))]) == ''


def test_array_values_from_the_parameter_services_are_lists():
    # `ros2 param set` hands a double array over as array.array('d').
    values = servo.ServoParams()
    change = Change('workspace_min', array.array('d', [0.2, -0.4, 0.05]))
    assert refusal(values, [change]) == ''
    assert common.updated(values, [change]).workspace_min == (0.2, -0.4, 0.05)
    by_name = {item.name: item for item in fields(servo.ServoParams)}
    assert 'must be a list' in check_value(by_name['workspace_min'], 0.2)


def test_value_checks_of_the_pose_layouts():
    assert pose_values_refusal(()) == '' and pose_values_refusal((0.0,) * 6 + (1.0,)) == ''
    assert pose_values_refusal((0.0,) * 6 + (float('nan'),))
    assert corner_refusal((0.0, 0.1, 0.2)) == '' and corner_refusal((0.0, 0.1))


def test_the_kinematics_spec_is_shared_by_the_nodes_that_take_hand_poses():
    for spec_class in (learner.LearnerParams, servo.ServoParams, visualizer.VisualizerParams):
        assert issubclass(spec_class, KinematicsParams)
        assert KinematicsParams.combinations.items() <= spec_class.combinations.items()


def test_counter_keys_have_one_style():
    node = object.__new__(bridge.BridgeNode)  # counters() needs only the log
    node.log = type('Log', (), {'counts': {}})()
    keys = list(bridge.BridgeNode.counters(node)) + list(servo.COUNTERS.values())
    keys += list(learner.rejection_values({}, 0))
    for key in keys:
        assert re.fullmatch(r'[a-z0-9]+(_[a-z0-9]+)*', key), key
        assert not key.startswith(('rejected_', 'failed_', 'stale_', 'future_', 'wrong_')), key
