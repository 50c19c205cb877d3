"""The servo's state machine (visuomotor_ros.servo_machine) as a table of transitions.

Each row is one (state, input event) -> (next state, command kind, status
``state``/``hold``, warnings logged) of :func:`step`, pure: no node, no rclpy.
The starting states are reached by stepping the machine from its initial state
(or staged with the data a row needs) on the synthetic rig's exact parameters,
so that a step from a pose away from the goal lands on it (Sec. VI).
"""

import copy
from dataclasses import fields, is_dataclass, replace
import subprocess
import sys

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core.geometry import rotation_from_rotvec, transform_from
from visuomotor_ros.nodes.servo import ServoParams
from visuomotor_ros.servo_machine import (CaptureGoal, Clock, EXPLORE_DRAWS, FeaturesIn,
                                          goal_key, GoalIn, HandPose, initial_state, Inputs,
                                          MotionReport, ParametersIn, ParametersSet, Phase,
                                          SetGoal, status_values, step, Tick)

FRAME = 'left_camera_optical'
T0 = 100_000_000_000
MS = 1_000_000
SERVO = replace(ServoParams(), mode='servo')
EXPLORE = replace(SERVO, mode='explore')
IDLE = replace(SERVO, mode='idle')

RNG = np.random.default_rng(21)
RIG = synthetic.SyntheticRig()
HOME = synthetic.home_pose()
TARGETS = synthetic.scene_targets(RNG, HOME, RIG, n=5)
#: A pose a little away from the goal's (home): one exact step reaches home.
AWAY = HOME @ transform_from(rotation_from_rotvec([0.0, 0.04, 0.0]), [0.01, 0.0, 0.0])
#: Home shifted along the base x axis only: its step back is a pure translation.
SHIFTED = transform_from(np.eye(3), [0.02, 0.0, 0.0]) @ HOME


def features_at(pose, ids=range(5)):
    states, _ = RIG.project(pose, TARGETS)
    return {i: states[i] for i in ids}


def table_at(pose, confidence=0.9, ids=range(5), flat=False):
    states, _ = RIG.project(pose, TARGETS)
    return {i: (states[i], confidence, np.zeros((2, 36)) if flat else
                RIG.true_parameters(pose, TARGETS[i])) for i in ids}


GOAL = features_at(HOME)


def run(state, *events, params=SERVO, now=T0, pose=None, hand=HandPose(), newest=None):
    """Step ``state`` through ``events`` at ``now``; return the last state and output.

    The hand pose at the parameters' stamp is ``pose`` if given, else ``hand``.
    """
    out = None
    hand = HandPose(pose, 'ok') if pose is not None else hand
    for event in events:
        state, out = step(state, Inputs(event, now, params, hand, newest))
    return state, out


# -- starting states -------------------------------------------------------------------------

def holding(pose=AWAY, stamp=T0, **table):
    """Servo mode, nothing decided yet, a goal view and features and parameters at ``pose``."""
    s, _ = run(initial_state(), Clock(), SetGoal(GOAL), params=IDLE)
    s, _ = run(s, FeaturesIn(stamp, FRAME, features_at(pose)),
               ParametersIn(stamp, FRAME, table_at(pose, **table)), params=IDLE)
    return replace(s, phase=Phase.HOLDING)


def moving():
    s, _ = run(holding(), Tick(), pose=AWAY)
    assert s.phase is Phase.MOVING
    return s


def ended(state='reached', now=T0 + 10 * MS):
    """Return the state after a motion that ended at ``now`` with ``state``."""
    s = moving()
    s, _ = run(s, MotionReport(s.motion.key, state), now=now)
    return s


def refreshed(s, now, pose=AWAY):
    """``s`` with features and parameters at ``pose`` stamped ``now``."""
    return replace(s, features=(now, features_at(pose)), parameters=(now, table_at(pose)))


def backing_off():
    """Return the state backing off: a goal refused at T0 + 10 ms, inputs at T0 + 20 ms."""
    s, _ = run(refreshed(ended('unreachable'), T0 + 20 * MS), Tick(), now=T0 + 20 * MS,
               pose=AWAY)
    assert s.phase is Phase.BACKOFF
    return s


def converged():
    s, _ = run(holding(HOME), Tick())
    assert s.phase is Phase.CONVERGED
    return s


def converged_then_stale():
    """Return the converged state whose features went stale, then fresh ones at home."""
    s, _ = run(converged(), Tick(), now=T0 + 600 * MS)
    assert s.phase is Phase.CONVERGED and s.report.hold == 'stale_features'
    return replace(s, features=(T0 + 600 * MS, features_at(HOME)))


def exploring():
    """Explore mode: the first goal (home) out, its motion reached at T0 + 10 ms."""
    s, out = run(initial_state(), Clock(), Tick(), params=EXPLORE, newest=HOME)
    s, _ = run(s, MotionReport(s.motion.key, 'reached'), params=EXPLORE, now=T0 + 10 * MS)
    return s


def explorer_after_a_time_jump():
    """Return the exploring state after the clock went back: the explorer kept."""
    s, _ = run(exploring(), Clock(), params=EXPLORE, now=T0 - MS)
    assert s.motion_done is None and s.explorer is not None
    return s


def _stamped(state, now):
    return replace(state, features=(now, features_at(AWAY)))


def _box(low=None, high=None, params=SERVO):
    return replace(params, workspace_min=tuple(low if low is not None else params.workspace_min),
                   workspace_max=tuple(high if high is not None else params.workspace_max))


# -- the table -------------------------------------------------------------------------------

LATER = T0 + 400 * MS    # after the 0.3 s dwell, within the 0.5 s feature timeout
#: id: (starting state, event, keyword arguments of run) ->
#:     (phase, command kind or None, status 'state/hold', warnings logged (kinds)).
TABLE = {
    # idle
    'idle tick': (initial_state, Tick(), dict(params=IDLE),
                  (Phase.IDLE, None, 'idle/idle', ())),
    'idle tick in servo mode, no goal': (
        initial_state, Tick(), {}, (Phase.HOLDING, None, 'holding/no_goal', ('no_goal',))),
    'idle tick in explore mode, no hand pose yet (a wait)': (
        initial_state, Tick(), dict(params=EXPLORE), (Phase.HOLDING, None, 'holding/pose_wait',
                                                      ())),
    'idle tick in explore mode: home goal out': (
        initial_state, Tick(), dict(params=EXPLORE, newest=HOME),
        (Phase.MOVING, 'exploration', 'moving/moving', ())),
    'idle tick in explore mode, home_pose set': (
        initial_state, Tick(), dict(params=replace(EXPLORE, home_pose=(
            0.6, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0))),
        (Phase.MOVING, 'exploration', 'moving/moving', ())),
    'idle, mode set to servo': (initial_state, ParametersSet('idle'), {},
                                (Phase.HOLDING, None, 'idle/idle', ())),
    # holding (servo mode)
    'holding: no features (a wait)': (
        lambda: replace(holding(), features=None), Tick(), {},
        (Phase.HOLDING, None, 'holding/no_features', ())),
    'holding: stale features': (
        holding, Tick(), dict(now=T0 + 600 * MS),
        (Phase.HOLDING, None, 'holding/stale_features', ('stale_features',))),
    'holding: no parameters (a wait)': (
        lambda: replace(holding(), parameters=None), Tick(), {},
        (Phase.HOLDING, None, 'holding/no_parameters', ())),
    'holding: hand pose not yet received (a wait)': (
        holding, Tick(), {}, (Phase.HOLDING, None, 'holding/pose_wait', ())),
    'holding: hand pose missing': (
        holding, Tick(), dict(hand=HandPose(None, 'missing')),
        (Phase.HOLDING, None, 'holding/no_pose', ('no_pose',))),
    'holding: low confidence (a wait)': (
        lambda: holding(confidence=0.01), Tick(), dict(pose=AWAY),
        (Phase.HOLDING, None, 'holding/low_confidence', ())),
    'holding: too few targets': (
        lambda: holding(ids=(0, 1)), Tick(), dict(pose=AWAY),
        (Phase.HOLDING, None, 'holding/too_few_targets', ('too_few_targets',))),
    'holding: degenerate solve': (
        lambda: holding(flat=True), Tick(), dict(pose=AWAY),
        (Phase.HOLDING, None, 'holding/degenerate', ('degenerate',))),
    'holding: a step': (holding, Tick(), dict(pose=AWAY),
                        (Phase.MOVING, 'servo', 'moving/moving', ())),
    'holding: a step clamped into the box': (
        lambda: holding(SHIFTED), Tick(), dict(pose=SHIFTED, params=_box(
            low=(SHIFTED[0, 3] - 0.01, -0.6, 0.15))),
        (Phase.MOVING, 'servo', 'moving/moving', ('workspace clamped',))),
    'holding: the step leads out of the box': (
        lambda: holding(SHIFTED), Tick(), dict(pose=SHIFTED, params=_box(
            low=(SHIFTED[0, 3], -0.6, 0.15))),
        (Phase.HOLDING, None, 'holding/workspace', ('workspace',))),
    'holding: features at the goal, no parameters': (
        lambda: replace(holding(HOME), parameters=None), Tick(), {},
        (Phase.CONVERGED, None, 'converged/converged', ())),
    'holding: parameters arrive, a step at once': (
        lambda: replace(holding(), parameters=None), ParametersIn(T0, FRAME, table_at(AWAY)),
        dict(pose=AWAY), (Phase.MOVING, 'servo', 'moving/moving', ())),
    'holding: parameters in explore mode, stored only': (
        lambda: replace(holding(), parameters=None), ParametersIn(T0, FRAME, table_at(AWAY)),
        dict(pose=AWAY, params=EXPLORE), (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: parameters in a wrong frame': (
        holding, ParametersIn(T0, 'other', table_at(AWAY)), dict(pose=AWAY),
        (Phase.HOLDING, None, 'idle/idle', ('wrong frame',))),
    'holding: features': (holding, FeaturesIn(T0 + MS, FRAME, features_at(AWAY)), {},
                          (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: features in a wrong frame': (
        holding, FeaturesIn(T0, 'other', GOAL), {},
        (Phase.HOLDING, None, 'idle/idle', ('wrong frame',))),
    'holding: features from the future': (
        holding, FeaturesIn(T0 + 600 * MS, FRAME, GOAL), {},
        (Phase.HOLDING, None, 'idle/idle', ('future stamps',))),
    'holding: stale features arrive': (
        holding, FeaturesIn(T0 - 600 * MS, FRAME, GOAL), {},
        (Phase.HOLDING, None, 'idle/idle', ('stale messages',))),
    'holding: features out of order': (
        holding, FeaturesIn(T0 - MS, FRAME, GOAL), {},
        (Phase.HOLDING, None, 'idle/idle', ('out of order',))),
    'holding: empty features': (holding, FeaturesIn(T0 + MS, FRAME, {}), {},
                                (Phase.HOLDING, None, 'idle/idle', ('empty features',))),
    'holding: goal features': (holding, GoalIn(FRAME, GOAL), {},
                               (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: goal features in a wrong frame': (
        holding, GoalIn('other', GOAL), {}, (Phase.HOLDING, None, 'idle/idle',
                                             ('wrong frame',))),
    'holding: goal features without targets': (
        holding, GoalIn(FRAME, {}), {}, (Phase.HOLDING, None, 'idle/idle',
                                         ('rejected goal features',))),
    'holding: capture the goal': (holding, CaptureGoal(), {},
                                  (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: capture without fresh features': (
        holding, CaptureGoal(), dict(now=T0 + 600 * MS), (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: a motion report without a motion': (
        holding, MotionReport('100.000000000', 'reached'), {},
        (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: mode set to idle': (holding, ParametersSet('servo'), dict(params=IDLE),
                                  (Phase.IDLE, None, 'idle/idle', ())),
    'holding: the clock goes on': (holding, Clock(), dict(now=T0 + MS),
                                   (Phase.HOLDING, None, 'idle/idle', ())),
    'holding: the clock goes back': (holding, Clock(), dict(now=T0 - MS),
                                     (Phase.HOLDING, None, 'idle/idle', ('time jumps',))),
    # moving
    'moving: tick': (moving, Tick(), dict(now=T0 + MS),
                     (Phase.MOVING, None, 'moving/moving', ())),
    'moving: tick after the motion timeout': (
        moving, Tick(), dict(now=T0 + 5001 * MS),
        (Phase.SETTLING, None, 'moving/moving', ('motion timeouts',))),
    'moving: reached': (lambda: moving(), 'reached', {},
                        (Phase.SETTLING, None, 'moving/moving', ())),
    'moving: unreachable': (moving, 'unreachable', {},
                            (Phase.SETTLING, None, 'moving/moving', ('failed motions',))),
    'moving: rejected': (moving, 'rejected', {},
                         (Phase.SETTLING, None, 'moving/moving', ('failed motions',))),
    'moving: preempted': (moving, 'preempted', {}, (Phase.SETTLING, None, 'moving/moving', ())),
    'moving: still moving': (moving, 'moving', {}, (Phase.MOVING, None, 'moving/moving', ())),
    'moving: a report of another goal': (
        moving, MotionReport('1.000000000', 'reached'), {},
        (Phase.MOVING, None, 'moving/moving', ())),
    'moving: parameters, no decision': (
        moving, ParametersIn(T0 + MS, FRAME, table_at(AWAY)), dict(pose=AWAY),
        (Phase.MOVING, None, 'moving/moving', ())),
    'moving: mode set to explore': (
        moving, ParametersSet('servo'), dict(params=EXPLORE),
        (Phase.SETTLING, None, 'moving/moving', ())),
    'moving: mode set to idle': (moving, ParametersSet('servo'), dict(params=IDLE),
                                 (Phase.IDLE, None, 'moving/moving', ())),
    'moving: another parameter set': (moving, ParametersSet('servo'), {},
                                      (Phase.MOVING, None, 'moving/moving', ())),
    'moving: the clock goes back': (moving, Clock(), dict(now=T0 - MS),
                                    (Phase.HOLDING, None, 'moving/moving', ('time jumps',))),
    # settling (servo mode: parameters older than the motion's end)
    'settling: parameters from before the motion ended': (
        ended, Tick(), dict(now=T0 + 20 * MS, pose=AWAY),
        (Phase.SETTLING, None, 'moving/settling', ())),
    'settling: parameters from after it': (
        lambda: refreshed(ended(), T0 + 20 * MS), Tick(), dict(now=T0 + 20 * MS, pose=AWAY),
        (Phase.MOVING, 'servo', 'moving/moving', ())),
    'settling: the step says converged': (
        lambda: replace(ended(), parameters=(T0 + 20 * MS, table_at(HOME))), Tick(),
        dict(now=T0 + 20 * MS, pose=HOME), (Phase.CONVERGED, None, 'converged/converged', ())),
    # backoff
    'after a refused goal: backoff': (
        lambda: refreshed(ended('unreachable'), T0 + 20 * MS), Tick(),
        dict(now=T0 + 20 * MS, pose=AWAY), (Phase.BACKOFF, None, 'holding/backoff',
                                            ('backoff',))),
    'backoff: still waiting': (backing_off, Tick(), dict(now=T0 + 30 * MS, pose=AWAY),
                               (Phase.BACKOFF, None, 'holding/backoff', ('backoff',))),
    'backoff: the wait is over': (
        lambda: refreshed(backing_off(), T0 + 600 * MS), Tick(),
        dict(now=T0 + 600 * MS, pose=AWAY), (Phase.MOVING, 'servo', 'moving/moving', ())),
    'backoff: mode set to idle': (backing_off, ParametersSet('servo'), dict(params=IDLE),
                                  (Phase.IDLE, None, 'holding/backoff', ())),
    'backoff: mode set to explore (refusals forgotten)': (
        backing_off, ParametersSet('servo'), dict(params=EXPLORE),
        (Phase.HOLDING, None, 'holding/backoff', ())),
    'backoff: the clock goes back': (backing_off, Clock(), dict(now=T0 - MS),
                                     (Phase.HOLDING, None, 'holding/backoff', ('time jumps',))),
    # converged
    'converged: the features stay, no parameters, no hand pose': (
        lambda: replace(converged(), parameters=None), Tick(), dict(now=T0 + MS),
        (Phase.CONVERGED, None, 'converged/converged', ())),
    'converged: the features move away': (
        lambda: refreshed(converged(), T0 + MS), Tick(), dict(now=T0 + MS, pose=AWAY),
        (Phase.MOVING, 'servo', 'moving/moving', ())),
    'converged: the features go stale': (
        converged, Tick(), dict(now=T0 + 600 * MS),
        (Phase.CONVERGED, None, 'holding/stale_features', ('stale_features',))),
    'converged, features back (after stale ones)': (
        converged_then_stale, Tick(), dict(now=T0 + 600 * MS),
        (Phase.CONVERGED, None, 'converged/converged', ())),
    'converged: a new goal view': (converged, SetGoal(features_at(AWAY)), {},
                                   (Phase.HOLDING, None, 'converged/converged', ())),
    'converged: mode set to explore': (
        converged, ParametersSet('servo'), dict(params=EXPLORE),
        (Phase.HOLDING, None, 'converged/converged', ())),
    'converged: the clock goes back': (
        converged, Clock(), dict(now=T0 - MS),
        (Phase.CONVERGED, None, 'converged/converged', ('time jumps',))),
    # exploration after a motion
    'exploring: within the dwell': (
        exploring, Tick(), dict(params=EXPLORE, now=T0 + 100 * MS),
        (Phase.SETTLING, None, 'moving/settling', ())),
    'exploring: after the dwell, no features': (
        exploring, Tick(), dict(params=EXPLORE, now=LATER),
        (Phase.HOLDING, None, 'holding/no_features', ())),
    'exploring: after the dwell, stale features': (
        lambda: _stamped(exploring(), T0 - 200 * MS), Tick(), dict(params=EXPLORE, now=LATER),
        (Phase.HOLDING, None, 'holding/stale_features', ('stale_features',))),
    'exploring: after the dwell, the next goal': (
        lambda: _stamped(exploring(), LATER), Tick(), dict(params=EXPLORE, now=LATER),
        (Phase.MOVING, 'exploration', 'moving/moving', ())),
    'exploring, after the clock went back: the next goal at once': (
        explorer_after_a_time_jump, Tick(), dict(params=EXPLORE),
        (Phase.MOVING, 'exploration', 'moving/moving', ())),
    'exploring: every goal outside the box': (
        lambda: _stamped(exploring(), LATER), Tick(), dict(now=LATER, params=_box(
            high=(0.3, 0.6, 1.0), params=EXPLORE)),
        (Phase.HOLDING, None, 'holding/workspace',
         ('workspace refused',) * EXPLORE_DRAWS + ('workspace',))),
    'exploring: after a refused goal, backoff': (
        lambda: _stamped(replace(exploring(), failures=1), LATER), Tick(),
        dict(params=EXPLORE, now=LATER), (Phase.BACKOFF, None, 'holding/backoff',
                                          ('backoff',))),
}


def start(row):
    """Return the starting state and the event of a row (a motion state as a report)."""
    state, event = row[0](), row[1]
    if isinstance(event, str):
        event = MotionReport(state.motion.key, event, 'why')
    return state, event


def same(a, b):
    """Return whether two states (or their parts) are equal, arrays and explorers included."""
    if is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name))
                                          for f in fields(a))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    if hasattr(a, 'rng'):  # an Explorer
        return same({k: v for k, v in vars(a).items() if k != 'rng'},
                    {k: v for k, v in vars(b).items() if k != 'rng'}) and \
            a.rng.bit_generator.state == b.rng.bit_generator.state
    return a == b or (a != a and b != b)


@pytest.mark.parametrize('name', list(TABLE))
def test_transition(name):
    row = TABLE[name]
    phase, kind, status, warnings = row[3]
    state, event = start(row)
    before = copy.deepcopy(state)
    after, out = run(state, event, **row[2])
    assert same(state, before), 'step left its input state as it was'
    assert after.phase is phase, (after.phase, after.report)
    assert (out.command.kind if out.command else None) == kind
    shown, _, _ = status_values(after, row[2].get('params', SERVO).mode)
    assert '%s/%s' % (shown, after.report.hold) == status, after.report
    assert tuple(line.kind for line in out.logs if line.level == 'warn') == warnings, out.logs
    assert (after.motion is not None) == (after.phase is Phase.MOVING)
    assert (after.converged is not None) == (after.phase is Phase.CONVERGED)


def test_every_phase_is_a_starting_state_and_a_next_state_of_the_table():
    starts = {start(row)[0].phase for row in TABLE.values()}
    ends = {row[3][0] for row in TABLE.values()}
    assert starts == ends == set(Phase)
    print('\n%d transitions; from %s' % (len(TABLE), sorted(p.name for p in starts)))


def test_what_the_transitions_carry():
    # A servo step: the goal, stamped after every earlier goal, the motion keyed for the bridge.
    s, out = run(replace(moving(), motion=None, phase=Phase.HOLDING), Tick(), pose=AWAY)
    assert out.command.stamp_ns == T0 + 1 and s.motion.key == goal_key(T0 + 1)
    assert s.iteration == 2 and out.prediction.stamp == T0
    np.testing.assert_allclose(np.linalg.solve(AWAY, out.command.pose), out.prediction.motion)
    # Reached resets the refusals; refusals count up and back off; a timeout counts too.
    assert ended('reached').failures == 0 and ended('unreachable').failures == 1
    assert ended('preempted').report.outcome == 'preempted'
    s, _ = run(moving(), Tick(), now=T0 + 5001 * MS)
    assert s.failures == 1 and s.report.outcome == 'timeout' and s.motion_done == T0 + 5001 * MS
    # The clock going back forgets the timeline (and the poses after it) but not the goal.
    s, out = run(moving(), Clock(), now=T0 - MS)
    assert out.forget_poses_after == T0 - MS and s.goal is not None
    assert s.features is s.parameters is s.motion is s.motion_done is None
    assert s.last_goal_ns == -1 and s.latest == {}
    # The capture's answer; a new goal view restarts the iteration count.
    s, out = run(holding(), CaptureGoal())
    assert out.response == (True, 'goal captured: 5 targets at %d ns' % T0)
    assert run(holding(), CaptureGoal(), now=T0 + 600 * MS)[1].response[0] is False
    assert run(moving(), SetGoal(GOAL))[0].iteration == 0
    # The status goes out each tick, on /diagnostics each diagnostics_period.
    s, out = run(initial_state(), Tick(), params=IDLE)
    assert out.status == status_values(s, 'idle') and out.diagnostics
    s, out = run(s, Tick(), params=IDLE, now=T0 + 500 * MS)
    assert out.status.state == 'idle' and not out.diagnostics
    assert run(s, SetGoal(GOAL))[1].status is None, 'the status goes out on ticks'
    assert run(s, Tick(), params=IDLE, now=T0 + 1000 * MS)[1].diagnostics


def test_exploration_learns_from_the_views_after_its_motions():
    # After the home goal the view is remembered; after a random goal the explorer
    # shrinks its motions if a target left the view, not after a refused goal.
    s, _ = run(_stamped(exploring(), LATER), Tick(), params=EXPLORE, now=LATER)
    assert s.phase is Phase.MOVING and s.explore_view == frozenset(range(5))
    assert not s.explorer.last_was_home
    done = T0 + 500 * MS
    for outcome, ids, rejected in (('reached', range(4), 1), ('reached', range(5), 0),
                                   ('unreachable', range(4), 0)):
        after, _ = run(s, MotionReport(s.motion.key, outcome), params=EXPLORE, now=done)
        later = done + 600 * MS  # after the dwell and the backoff of a refused goal
        after = replace(after, features=(later, features_at(AWAY, ids)))
        after, out = run(after, Tick(), params=EXPLORE, now=later)
        assert out.command is not None and after.explorer.rejected == rejected, outcome
    assert s.explorer.rejected == 0 and s.explorer.count == 2, 'the input state is kept'


def test_converged_is_held_while_the_goal_holds_and_waits_are_not_warnings():
    # Issue 14: at the goal with one target's goal 20 px off the servo converges, sends
    # nothing and stays converged without parameters or hand poses; waits log at info.
    goal = dict(GOAL)
    goal[4] = goal[4] + np.array([20.0, 0.0, 20.0, 0.0])
    s, _ = run(holding(HOME), SetGoal(goal), params=IDLE)
    s, out = run(s, Tick(), pose=HOME)
    assert s.phase is Phase.CONVERGED and out.command is None
    assert s.report.outliers.keys() == {4} and s.report.inliers == 4
    for k in range(1, 40):
        now = T0 + k * 50 * MS
        s, out = run(s, Clock(), FeaturesIn(now, FRAME, features_at(HOME)), now=now)
        s, out = run(s, Tick(), now=now)
        assert s.phase is Phase.CONVERGED and s.report.hold == 'converged'
        assert out.command is None and not out.logs
    s, out = run(holding(), Tick())
    assert s.report.hold == 'pose_wait'
    assert [(line.level, line.kind) for line in out.logs] == [('info', 'pose_wait')]
    state, warn, values = status_values(s, 'servo')
    assert state == 'holding' and not warn and values['hold'] == 'pose_wait'
    assert status_values(replace(s, report=replace(s.report, hold='degenerate')), 'servo')[1]


def test_the_verdict_on_features_is_decided_when_they_come_and_only_for_them():
    """Features in servo mode carry the stop rule's verdict; parameters decide with it.

    It is the verdict ``convergence`` gives; a new goal or another tolerance
    after the features is decided afresh (at the goal: converged under the
    goal, not under a goal moved away; not under a tolerance below the error);
    parameters of the features' stamp take it, those of another stamp their own.
    """
    from visuomotor_ros.servoing import convergence
    s, _ = run(initial_state(), Clock(), SetGoal(GOAL))
    features = features_at(HOME)
    features[0] = features[0] + 0.02   # 0.02 px off the goal: converged at the default rule
    s, _ = run(s, FeaturesIn(T0, FRAME, features))
    held_features, held_goal, rule, verdict = s.verdict
    assert held_features is s.features[1] and held_goal is s.goal
    assert rule == (SERVO.tolerance, SERVO.outlier_threshold, SERVO.min_targets)
    assert verdict == convergence(features, GOAL, *rule) and verdict.converged
    # The learner's parameters of these features: their states.
    table = {i: (features[i],) + entry[1:] for i, entry in table_at(HOME).items()}
    after, _ = run(s, ParametersIn(T0, FRAME, table), pose=HOME)
    assert after.phase is Phase.CONVERGED
    moved_goal = {i: v + 5.0 for i, v in GOAL.items()}
    after, out = run(s, SetGoal(moved_goal), ParametersIn(T0, FRAME, table), pose=HOME)
    assert after.phase is Phase.MOVING and out.command is not None
    strict = replace(SERVO, tolerance=0.001)
    after, out = run(s, ParametersIn(T0, FRAME, table), params=strict, pose=HOME)
    assert after.phase is Phase.MOVING and out.command is not None
    # Parameters of the features' frame are judged by the features' verdict: not converged
    # at 0.004 px under 0.001, although their (here exact) states would be.
    after, out = run(s, ParametersIn(T0, FRAME, table_at(HOME)), params=strict, pose=HOME)
    assert after.phase is Phase.MOVING and out.command is not None
    after, out = run(s, ParametersIn(T0 + 1, FRAME, table_at(HOME)), params=strict, pose=HOME)
    assert after.phase is Phase.CONVERGED, 'another frame: its own states decide'
    explore, _ = run(initial_state(), Clock(), SetGoal(GOAL), params=EXPLORE)
    explore, _ = run(explore, FeaturesIn(T0, FRAME, features), params=EXPLORE)
    assert explore.verdict is None, 'decided in servo mode only'


def test_goal_key_is_the_bridges_goal_stamp():
    from visuomotor_ros.conversions import stamp_from_nanoseconds
    from visuomotor_ros.interfaces import format_stamp
    expected = {0: '0.000000000', 1: '0.000000001', 999_999_999: '0.999999999',
                12_000_000_034: '12.000000034', 1_000_000_000: '1.000000000'}
    for ns, key in expected.items():
        assert goal_key(ns) == key
        assert format_stamp(stamp_from_nanoseconds(ns)) == key  # the key of a message's stamp


def test_the_machine_needs_no_rclpy():
    code = ('import sys; import visuomotor_ros.servo_machine; '
            "sys.exit('rclpy' in sys.modules)")
    assert subprocess.run([sys.executable, '-c', code]).returncode == 0
