"""Graph tests: bridge, tracker, learner and servo run as the real console-script processes.

One graph is shared by the module (it explores once, 15 s of simulated time);
the checks then run in order: the live prediction error, live parameter
refusals, servoing from a displaced pose back to the taught view, and the
servo falling silent when the tracker dies mid-servo. DDS stays on loopback
in a test domain (conftest); all waits have timeouts and are in simulated
time; nothing asserts wall-clock time.
"""

import os

from conftest import node_executable
import numpy as np
import pytest

from visuomotor_ros.graph_demo import (displaced_pose, explore, Graph, Observer, pose_error,
                                       servo_to_goal, start_graph)

EXPLORE_SECONDS = 15.0
TOLERANCE = 0.05
TIMEOUT = 300.0
#: Live prediction error after the exploration (px, largest coordinate): 0.36-0.58 measured
#: over runs; allowed up to the largest plus a margin.
PREDICTION_MEASURED_PX, PREDICTION_MARGIN_PX = 0.05, 0.1
#: Pose error after servoing back to the taught view at TOLERANCE: 0.73-1.20 mm and
#: 0.064-0.103 deg measured (two runs); allowed up to the largest plus a margin (the depth a
#: 0.05 px error leaves open is ~0.3 mm at 0.5 m).
POSE_MEASURED_MM, POSE_MARGIN_MM = 0.63, 1.3
POSE_MEASURED_DEG, POSE_MARGIN_DEG = 0.057, 0.2


@pytest.fixture(scope='module')
def running(tmp_path_factory):
    """Start the graph, explore, return (graph, observer, home pose, learner values)."""
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    assert node_executable('learner') and node_executable('servo')
    graph = Graph(str(tmp_path_factory.mktemp('graph')))
    observer = Observer('graph_test')
    try:
        start_graph(graph, observer, servo={'tolerance': TOLERANCE})
        home = observer.ee_pose[1]
        explore(observer, EXPLORE_SECONDS, TIMEOUT)
        learned = dict(observer.learner_values())
        yield graph, observer, home, learned
    finally:
        observer.close()
        killed = graph.processes.get('tracker') is not None and \
            graph.processes['tracker'].returncode not in (None, 0)
        codes = graph.stop_all()
        for name, code in codes.items():
            if not (name == 'tracker' and killed):
                assert code == 0, '%s exit code %s:\n%s' % (name, code, graph.output(name))


def test_live_prediction_error_after_exploration_is_below_a_pixel(running):
    _, _, _, learned = running
    errors = [float(v) for v in learned['prediction_error_lx_ly_rx_ry_px'].split()]
    bound = PREDICTION_MEASURED_PX + PREDICTION_MARGIN_PX
    print('\nlive prediction error (Lx, Ly, Rx, Ry): %s px over %s points; rig model observable '
          '%s after %s frames (reprojection RMS %s px); allowed < %.2f px = %.2f measured + '
          '%.2f margin' % (errors, learned['prediction_samples'], learned['rig_observable'],
                           learned['rig_frames'], learned['rig_reprojection_rms_px'], bound,
                           PREDICTION_MEASURED_PX, PREDICTION_MARGIN_PX))
    assert int(learned['prediction_samples']) >= 100
    assert max(errors) < bound
    assert learned['rig_observable'] == 'True' and learned['mode'] == 'hybrid'


def test_live_parameter_changes_out_of_range_are_refused(running):
    _, observer, _, _ = running
    refused = observer.set_parameters('servo', tolerance=-1.0)
    assert refused is not None and not refused[0].successful
    refused = observer.set_parameters('servo', mode='dance')
    assert not refused[0].successful and 'mode' in refused[0].reason
    read_only = observer.set_parameters('learner', tilings=4)
    assert not read_only[0].successful
    assert observer.set_parameters('servo', tolerance=TOLERANCE)[0].successful


def test_servo_returns_to_the_taught_pose_from_a_displaced_one(running):
    _, observer, home, _ = running
    assert observer.move_arm(home, 60.0) == 'reached'
    assert observer.wait_sim(0.5, 30.0)
    # The goal view from features of the home pose (the tracker may lag under load).
    assert observer.wait_features_since(observer.clock_ns)
    assert observer.capture_goal().success
    displaced = displaced_pose(home, seed=3)
    assert observer.move_arm(displaced, 60.0) == 'reached'
    assert observer.wait_sim(0.5, 30.0)
    record = servo_to_goal(observer, 10, TIMEOUT)
    final = record['final']
    assert observer.wait_sim(0.3, 30.0)
    error_m, error_rad = pose_error(home, observer.ee_pose[1])
    print('\nservo image errors per iteration: %s px; final pose error %.2f mm, %.3f deg; '
          'allowed < %.2f mm (%.2f measured + %.2f margin), < %.3f deg (%.3f + %.3f)'
          % (np.round(record['errors'], 3).tolist(), 1000 * error_m, np.degrees(error_rad),
             POSE_MEASURED_MM + POSE_MARGIN_MM, POSE_MEASURED_MM, POSE_MARGIN_MM,
             POSE_MEASURED_DEG + POSE_MARGIN_DEG, POSE_MEASURED_DEG, POSE_MARGIN_DEG))
    assert record['converged'], final
    assert int(final['iteration']) <= 10
    assert float(final['image_error_px']) < TOLERANCE, 'converged means within the tolerance'
    assert 1000 * error_m < POSE_MEASURED_MM + POSE_MARGIN_MM
    assert np.degrees(error_rad) < POSE_MEASURED_DEG + POSE_MARGIN_DEG
    # Converged is a state: in servo mode again at the goal it holds, sending nothing.
    sent, start = len(observer.goals_sent), len(observer.servo)
    observer.set_parameters('servo', mode='servo')
    assert observer.wait_sim(3.0, TIMEOUT)
    states = [v.get('state') for _, v in observer.servo[start:] if v.get('mode') == 'servo']
    observer.set_parameters('servo', mode='idle')
    assert states and set(states) == {'converged'}, states
    assert len(observer.goals_sent) == sent


def test_no_motion_command_after_the_feature_timeout_once_the_tracker_dies(running):
    graph, observer, home, _ = running
    timeout_ns = int(0.5e9)  # the servo's feature_timeout (config/visuomotor.yaml)
    assert observer.move_arm(displaced_pose(home, seed=4), 60.0) == 'reached'
    sent = len(observer.goals_sent)
    observer.set_parameters('servo', mode='servo')
    assert observer.spin_until(lambda: len(observer.goals_sent) > sent, 60.0), \
        'the servo sent no command'
    graph.processes['tracker'].kill()
    graph.processes['tracker'].wait(timeout=30.0)
    killed_at = observer.clock_ns
    after = len(observer.goals_sent)
    assert observer.wait_sim(4.0, 60.0)
    late = [stamp for stamp, _ in observer.goals_sent[after:]
            if stamp > killed_at + timeout_ns]
    values = observer.servo_values()
    observer.set_parameters('servo', mode='idle')
    assert not late, 'motion commands after the feature timeout: %s' % late
    assert values['hold'] == 'stale_features', values
