"""The servo node as a state machine without rclpy: states, inputs, outputs, one transition.

:func:`step` takes the servo's :class:`ServoState` and one :class:`Inputs` (an
event, the node clock, the node's parameters, the hand pose) and returns the
next state and an :class:`Output`: the goal to send if any, the prediction
to publish, what to log at which level, the status to publish (on ticks). It
never mutates its arguments; the node (``visuomotor_ros.nodes.servo``) only
translates messages into events and publishes what comes out, as MoveIt
Servo keeps its servo calculation apart from the node and reports a status
code. Here the status code is the *hold* (a key of
:data:`visuomotor_ros.servoing.HOLD_REASONS`: why nothing was sent at the last
decision) and :class:`Phase` is the state the servo is in::

    IDLE ----mode explore/servo----> HOLDING <----------------------------+
    HOLDING --goal sent--> MOVING --reached/refused/timeout--> SETTLING   |
    SETTLING --dwell, settle_time over--> (decide: MOVING or a hold) -----+
    SETTLING/HOLDING --refused in a row--> BACKOFF --wait over--> (decide)
    HOLDING --stop rule met--> CONVERGED --features moved away--> (decide)
    any --mode idle--> IDLE;  any --clock back--> HOLDING (CONVERGED, IDLE kept)

The holds of one decision are checked in a fixed order (servo mode: goal,
features, converged, parameters, settling, backoff, hand pose, the step of
:func:`visuomotor_ros.servoing.servo_step`; explore mode: home pose, dwell,
backoff, features, the workspace box). A decision happens on every tick
(``control_period``) and, in servo mode with nothing in flight, as soon as
fresh parameters arrive.
"""

import copy
from dataclasses import dataclass, field, fields
import enum
from typing import NamedTuple

import numpy as np

from visuomotor_ros.core.geometry import (invert_transform, rotation_angle,
                                          rotation_from_quaternion, transform_from)
from visuomotor_ros.servoing import (backoff_delay, clamp_to_workspace, convergence,
                                     converged_detail, Explorer, format_outliers, HOLD_REASONS,
                                     in_box, moved_away, servo_step)

#: Holds that are part of normal operation (not logged as warnings).
QUIET_HOLDS = ('idle', 'moving', 'settling', 'converged')
#: Waits of normal operation: logged at level info (rate-limited) and counted.
WAIT_HOLDS = ('no_features', 'no_parameters', 'low_confidence', 'pose_wait')
#: Exploration goals drawn per control tick at most when they fall outside the workspace.
EXPLORE_DRAWS = 10
#: Motion states of the robot's ``motion_status`` that end the motion in flight.
MOTION_ENDS = ('reached', 'unreachable', 'rejected', 'preempted')
#: The ``state`` of ``servo/status`` for each hold; 'holding' for the others.
STATUS_STATES = {'converged': 'converged', 'moving': 'moving', 'settling': 'moving',
                 'idle': 'idle'}


class Phase(enum.Enum):
    """The state of the servo (the ``hold`` of its status says why nothing went out)."""

    IDLE = 'idle'            #: mode idle: sends nothing
    HOLDING = 'holding'      #: explore or servo mode, nothing in flight, nothing to send now
    MOVING = 'moving'        #: a goal is out: waiting for the robot's report or the timeout
    SETTLING = 'settling'    #: a motion ended: waiting for the dwell or later features
    BACKOFF = 'backoff'      #: goals refused in a row: waiting before the next one
    CONVERGED = 'converged'  #: at the goal: held until the inliers' features move away


#: The phase a hold leaves the servo in, unless it is converged (the others: HOLDING).
HOLD_PHASES = {'idle': Phase.IDLE, 'moving': Phase.MOVING, 'settling': Phase.SETTLING,
               'backoff': Phase.BACKOFF, 'converged': Phase.CONVERGED}


class Motion(NamedTuple):
    """A goal in flight: the bridge's ``goal_stamp`` key, when it went out (ns), its kind."""

    key: str
    sent_ns: int
    kind: str


class ConvergedView(NamedTuple):
    """The inliers' features ``{id: (4,)}`` when the servo converged, and their ids."""

    reference: dict
    inliers: tuple


@dataclass(frozen=True)
class Report:
    """What ``servo/status`` tells of the last decision and the last motion.

    ``hold`` is a key of :data:`HOLD_REASONS` and ``detail`` its text; the
    measures (px) are those of the last solve or stop-rule verdict; ``outcome``
    is how the last motion ended ('reached', 'unreachable', 'rejected',
    'preempted', 'timeout').
    """

    hold: str = 'idle'
    detail: str = ''
    error: float = float('nan')
    residual: float = float('nan')
    scale: float = 1.0
    targets: int = 0
    outliers: dict = field(default_factory=dict)
    inliers: int = 0
    outcome: str = ''
    outcome_reason: str = ''


@dataclass(frozen=True)
class ServoState:
    """Everything the servo remembers between two events (never mutated: see :func:`step`).

    Stamps and times are node-clock nanoseconds. ``features`` is ``(stamp,
    {id: (4,)})``, ``parameters`` ``(stamp, {id: (state (4,), confidence,
    theta (2, 36))})``; ``motion`` is set in :attr:`Phase.MOVING` only and
    ``converged`` in :attr:`Phase.CONVERGED` only.
    """

    phase: Phase = Phase.IDLE
    report: Report = Report()
    goal: dict = None
    features: tuple = None
    parameters: tuple = None
    latest: dict = field(default_factory=dict)  # newest accepted stamp per input
    motion: Motion = None
    motion_done: int = None     # when the last motion ended
    last_goal_ns: int = -1
    sent_goal: np.ndarray = None
    clock_ns: int = None        # the clock at the last clocked event (time jumps)
    failures: int = 0           # goals refused in a row (backoff)
    iteration: int = 0
    explorer: Explorer = None
    explore_view: frozenset = None
    converged: ConvergedView = None
    last_diagnostics_ns: int = None
    #: ``(features, goal, rule, Convergence)``: the stop rule's verdict on those features
    #: (the objects held in ``features`` and ``goal``), decided when they came, off the path
    #: from parameters to a goal (:func:`_verdict`).
    verdict: tuple = None


# -- inputs -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Clock:
    """The node read its clock: a clock going back forgets the old timeline."""


@dataclass(frozen=True)
class Tick:
    """The control timer fired: time out motions, decide, publish the status."""


@dataclass(frozen=True)
class FeaturesIn:
    """Parsed STEREO_FEATURES ``{id: (4,)}`` with their header stamp (ns) and frame."""

    stamp: int
    frame: str
    features: dict


@dataclass(frozen=True)
class ParametersIn:
    """A parsed PARAMETERS table ``{id: (state, confidence, theta)}``, stamp (ns) and frame."""

    stamp: int
    frame: str
    table: dict


@dataclass(frozen=True)
class GoalIn:
    """Parsed goal STEREO_FEATURES from the ``goal_features`` topic and their frame."""

    frame: str
    features: dict


@dataclass(frozen=True)
class SetGoal:
    """Take ``features`` ``{id: (4,)}`` as the goal view (no checks)."""

    features: dict


@dataclass(frozen=True)
class CaptureGoal:
    """The ``~/capture_goal`` service: the newest fresh features become the goal view."""


@dataclass(frozen=True)
class MotionReport:
    """The robot's ``motion_status``: the goal's key, its state and the reason."""

    goal_stamp: str
    state: str
    reason: str = ''


@dataclass(frozen=True)
class ParametersSet:
    """The node's parameters changed (``Inputs.params`` holds the new ones)."""

    old_mode: str


class HandPose(NamedTuple):
    """The hand pose (4, 4) at the parameters' stamp, or None, and the lookup's status.

    ``status``: 'ok', 'wait' (no pose that recent yet) or 'missing'.
    """

    pose: np.ndarray = None
    status: str = 'wait'


@dataclass(frozen=True)
class Inputs:
    """One event and what the servo sees with it.

    Attributes
    ----------
    event : Clock, Tick, FeaturesIn, ParametersIn, GoalIn, SetGoal, CaptureGoal,
            MotionReport or ParametersSet
    now : int
        Node clock (ns).
    params : ServoParams
        The node's parameters (any object with their fields).
    hand_pose : HandPose
        The hand pose at the stamp of the parameters the decision would use.
    newest_pose : array, shape (4, 4) or None
        The newest hand pose (the exploration's home when ``home_pose`` is empty).
    """

    event: object
    now: int
    params: object
    hand_pose: HandPose = HandPose()
    newest_pose: np.ndarray = None


# -- outputs ----------------------------------------------------------------------------------

class Command(NamedTuple):
    """A goal to publish: the hand pose (4, 4) in the base frame, its stamp (ns), its kind."""

    pose: np.ndarray
    stamp_ns: int
    kind: str


class Prediction(NamedTuple):
    """A servo step from the hand ``pose`` to the ``goal`` (4, 4 each).

    From the parameters at ``stamp`` (ns), their ``table``.
    """

    stamp: int
    table: dict
    pose: np.ndarray
    goal: np.ndarray

    @property
    def motion(self):
        """Return the step as a transform in the hand frame (4, 4), made when asked.

        After the goal is published, and only if anyone listens for the prediction.
        """
        # Both rigid (pose checked, goal made from it): the inverse is the transpose's.
        return invert_transform(self.pose) @ self.goal


class Log(NamedTuple):
    """A line to log: level 'info' or 'warn'; ``kind`` '' is a plain line, else a counted one.

    Counted kinds go to the node's rate-limited logger (its counters of
    ``servo/status``), plain lines to the logger as they are.
    """

    level: str
    text: str
    kind: str = ''


@dataclass(frozen=True)
class Output:
    """What the node does after one event.

    Attributes
    ----------
    command : Command or None
        The goal to publish on ``goal_topic``.
    prediction : Prediction or None
        What to publish on ``servo/predicted`` (if anyone listens).
    logs : tuple of Log
    status : Status or None
        The status to publish on ``servo/status`` (each tick), without the node's
        counters and pose buffer figures.
    diagnostics : bool
        Publish the status on ``/diagnostics`` too (each ``diagnostics_period``).
    forget_poses_after : int or None
        The clock went back to this time (ns): drop the hand poses stamped later.
    response : tuple (bool, str) or None
        The ``~/capture_goal`` response: success and message.
    """

    command: Command = None
    prediction: Prediction = None
    logs: tuple = ()
    status: 'Status' = None
    diagnostics: bool = False
    forget_poses_after: int = None
    response: tuple = None


class Status(NamedTuple):
    """The servo's part of ``servo/status``.

    ``state`` is 'idle', 'moving', 'converged' or 'holding'; ``warn`` whether it
    holds for a reason that is not a wait of normal operation (the status is
    then WARN); ``values`` ``{key: value}`` in the order of the status (see
    docs/nodes.md).
    """

    state: str
    warn: bool
    values: dict


class _Draft:
    """The output of one event as it is being decided (local to :func:`step`)."""

    def __init__(self):
        self.values, self.logs = {}, []

    def log(self, level, text, kind=''):
        self.logs.append(Log(level, text, kind))

    def output(self):
        return Output(logs=tuple(self.logs), **self.values)


def _replace(obj, **changes):
    """Return ``dataclasses.replace(obj, **changes)`` for the machine's frozen dataclasses.

    The same object (every field copied, ``changes`` set; none of these classes
    has a ``__post_init__``), without calling ``__init__`` with every field: a
    decision replaces the state several times, and ``dataclasses.replace`` of
    :class:`ServoState` costs a few microseconds each. An unknown field raises
    ``TypeError`` as ``replace`` does.
    """
    names = _FIELDS.get(type(obj))
    if names is None:
        names = _FIELDS[type(obj)] = frozenset(f.name for f in fields(obj))
    if not names.issuperset(changes):
        unknown = ', '.join(sorted(set(changes) - names))
        raise TypeError('%s has no field %s' % (type(obj).__name__, unknown))
    new = object.__new__(type(obj))
    new.__dict__.update(obj.__dict__)
    new.__dict__.update(changes)
    return new


#: The field names of each dataclass :func:`_replace` has seen.
_FIELDS = {}


def initial_state():
    """Return the state of a servo that has just started (idle until its first decision)."""
    return ServoState()


def goal_key(stamp_ns):
    """Return the bridge's ``goal_stamp`` key ``'sec.nanosec'`` of a goal stamped ``stamp_ns``."""
    return '%d.%09d' % divmod(int(stamp_ns), 1_000_000_000)


def step(state, inputs):
    """Return the next state and the output of one event (pure: the arguments stay as they are).

    Parameters
    ----------
    state : ServoState
    inputs : Inputs

    Returns
    -------
    state : ServoState
    output : Output
    """
    draft = _Draft()
    state = _HANDLERS[type(inputs.event)](state, inputs, draft)
    return state, draft.output()


# -- events -----------------------------------------------------------------------------------

def _on_clock(s, i, out):
    if s.clock_ns is not None and i.now < s.clock_ns:
        out.log('warn', 'the clock went back %.3f s (the simulation restarted?): features, '
                'parameters, hand poses and the motion in flight are forgotten'
                % ((s.clock_ns - i.now) / 1e9), 'time jumps')
        out.values['forget_poses_after'] = i.now
        phase = s.phase if s.phase in (Phase.IDLE, Phase.CONVERGED) else Phase.HOLDING
        s = _replace(s, phase=phase, features=None, parameters=None, motion=None,
                     motion_done=None, last_goal_ns=-1, latest={}, failures=0)
    return _replace(s, clock_ns=i.now)


def _on_tick(s, i, out):
    p, now = i.params, i.now
    if p.mode == 'idle':
        s = _hold(s, p, out, 'idle')
    elif s.motion is not None:
        if now - s.motion.sent_ns > p.motion_timeout * 1e9:
            out.log('warn', '%s goal %s not done after %g s; going on'
                    % (s.motion.kind, s.motion.key, p.motion_timeout), 'motion timeouts')
            s = _motion_ended(_replace(s, failures=s.failures + 1, report=_replace(
                s.report, outcome='timeout', outcome_reason='')), now, p)
        else:
            s = _hold(s, p, out, 'moving')
    elif p.mode == 'explore':
        s = _explore(s, i, out)
    else:
        s = _servo(s, i, out)
    out.values['status'] = status_values(s, p.mode)
    last = s.last_diagnostics_ns
    if last is None or now < last or now - last >= p.diagnostics_period * 1e9:
        out.values['diagnostics'] = True
        s = _replace(s, last_diagnostics_ns=now)
    return s


def _admit(s, i, kind, stamp, frame, out):
    """Return the state and ``stamp`` if the frame and stamp are acceptable, else None."""
    p, now = i.params, i.now
    timeout = int(p.feature_timeout * 1e9)
    if p.features_frame and frame != p.features_frame:
        out.log('warn', '%s in frame %r refused, expected %r' % (kind, frame, p.features_frame),
                'wrong frame')
    elif stamp > now + timeout:
        out.log('warn', '%s stamped %.3f s ahead of the clock refused'
                % (kind, (stamp - now) / 1e9), 'future stamps')
    elif now - stamp > timeout:
        out.log('warn', '%s %.3f s old refused (feature_timeout %g s)'
                % (kind, (now - stamp) / 1e9, p.feature_timeout), 'stale messages')
    elif stamp < s.latest.get(kind, -1):
        out.log('warn', '%s stamped %.3f s before the previous ones refused'
                % (kind, (s.latest[kind] - stamp) / 1e9), 'out of order')
    else:
        return _replace(s, latest={**s.latest, kind: stamp}), stamp
    return s, None


def _on_features(s, i, out):
    e = i.event
    s, stamp = _admit(s, i, 'features', e.stamp, e.frame, out)
    if stamp is None:
        return s
    if not e.features:
        out.log('warn', 'features without any target', 'empty features')
    s = _replace(s, features=(stamp, e.features))
    if i.params.mode == 'servo' and s.goal is not None:
        # Decided now, while the learner works on the same features: not again on parameters.
        s = _replace(s, verdict=(e.features, s.goal, _rule(i.params), _verdict(s, i.params)))
    return s


def _on_parameters(s, i, out):
    e = i.event
    s, stamp = _admit(s, i, 'parameters', e.stamp, e.frame, out)
    if stamp is None:
        return s
    s = _replace(s, parameters=(stamp, e.table))
    # Event-driven: decide at once (the tick stays for timeouts, holds and status).
    if i.params.mode == 'servo' and s.motion is None:
        s = _servo(s, i, out)
    return s


def _on_goal(s, i, out):
    p, e = i.params, i.event
    if p.features_frame and e.frame != p.features_frame:
        out.log('warn', 'goal features in frame %r refused, expected %r'
                % (e.frame, p.features_frame), 'wrong frame')
        return s
    if not e.features:
        out.log('warn', 'goal features rejected: no target in the goal view',
                'rejected goal features')
        return s
    return _on_set_goal(s, _replace(i, event=SetGoal(e.features)), out)


def _on_set_goal(s, i, out):
    goal = {int(k): np.asarray(v, dtype=float).copy() for k, v in i.event.features.items()}
    out.log('info', 'goal view: %d targets' % len(goal))
    phase = Phase.HOLDING if s.phase is Phase.CONVERGED else s.phase
    return _replace(s, goal=goal, iteration=0, converged=None, phase=phase)


def _on_capture(s, i, out):
    if s.features is None or not s.features[1] or not _fresh(s.features[0], i):
        out.values['response'] = (False, 'no features with targets newer than %g s to capture'
                                  % i.params.feature_timeout)
        return s
    s = _on_set_goal(s, _replace(i, event=SetGoal(s.features[1])), out)
    out.values['response'] = (True, 'goal captured: %d targets at %d ns'
                              % (len(s.goal), s.features[0]))
    return s


def _on_motion_report(s, i, out):
    e = i.event
    if s.motion is None or e.goal_stamp != s.motion.key or e.state not in MOTION_ENDS:
        return s
    failures = s.failures
    if e.state in ('unreachable', 'rejected'):
        failures += 1
        out.log('warn', '%s goal %s %s: %s' % (s.motion.kind, s.motion.key, e.state, e.reason),
                'failed motions')
    elif e.state == 'reached':
        failures = 0
    report = _replace(s.report, outcome=e.state, outcome_reason=e.reason)
    return _motion_ended(_replace(s, failures=failures, report=report), i.now, i.params)


def _on_parameters_set(s, i, out):
    mode = i.params.mode
    if mode == i.event.old_mode:
        return s
    if s.motion is not None:  # its goal may be replaced: do not wait for it
        s = _motion_ended(s, i.now, i.params)
    out.log('info', 'mode %s -> %s' % (i.event.old_mode, mode))
    phase = Phase.IDLE if mode == 'idle' else (
        Phase.SETTLING if s.phase is Phase.SETTLING else Phase.HOLDING)
    return _replace(s, explorer=None, iteration=0, failures=0, converged=None, phase=phase)


_HANDLERS = {Clock: _on_clock, Tick: _on_tick, FeaturesIn: _on_features,
             ParametersIn: _on_parameters, GoalIn: _on_goal, SetGoal: _on_set_goal,
             CaptureGoal: _on_capture, MotionReport: _on_motion_report,
             ParametersSet: _on_parameters_set}


# -- decisions --------------------------------------------------------------------------------

def _hold(s, p, out, reason, detail=''):
    """Send nothing this decision and say why (logged by how normal the wait is)."""
    detail = detail or HOLD_REASONS[reason]
    text = 'servo holds (%s mode): %s' % (p.mode, detail)
    if reason in WAIT_HOLDS:
        out.log('info', text, reason)
    elif reason not in QUIET_HOLDS:
        out.log('warn', text, reason)
    phase = HOLD_PHASES.get(reason, Phase.HOLDING)
    if s.converged is not None:  # features may go missing while converged: still converged
        phase = Phase.CONVERGED
    return _replace(s, phase=phase, report=_replace(s.report, hold=reason, detail=detail))


def _fresh(stamp, i):
    return i.now - stamp <= i.params.feature_timeout * 1e9


def _motion_ended(s, now, p):
    phase = Phase.IDLE if p.mode == 'idle' else Phase.SETTLING
    return _replace(s, motion=None, motion_done=now, phase=phase)


def _backoff(s, p, now):
    """Return the ``backoff`` hold's detail while the wait after refused goals lasts, else ''."""
    delay = backoff_delay(s.failures, p.retry_backoff, p.retry_backoff_max)
    if not delay or s.motion_done is None:
        return ''
    left = delay - (now - s.motion_done) / 1e9
    if left <= 0.0:
        return ''
    return '%d goals refused in a row (last %s: %s); next in %.2f s' % (
        s.failures, s.report.outcome, s.report.outcome_reason, left)


def send(s, pose, kind, now):
    """Return the state with the goal ``pose`` (4, 4) in flight, and the command to publish.

    The goal is stamped ``now`` (ns) or just after the previous goal (the stamp
    is the robot's key of the goal); ``kind`` is 'servo' or 'exploration'.
    """
    stamp_ns = max(now, s.last_goal_ns + 1)
    return (_replace(s, phase=Phase.MOVING, last_goal_ns=stamp_ns, sent_goal=pose,
                     motion=Motion(goal_key(stamp_ns), now, kind)),
            Command(pose, stamp_ns, kind))


def _send(s, out, pose, kind, now):
    s, out.values['command'] = send(s, pose, kind, now)
    return s


def _home(p, newest_pose):
    """Return the exploration's home: ``home_pose`` if set, else the newest hand pose."""
    if p.home_pose:
        return transform_from(rotation_from_quaternion(p.home_pose[3:]), p.home_pose[:3])
    return newest_pose


def _explore(s, i, out):
    p, now = i.params, i.now
    if s.explorer is None:
        home = _home(p, i.newest_pose)
        if home is None:  # no hand pose yet (start-up, a clock jump back): a wait
            return _hold(s, p, out, 'pose_wait', 'no hand pose received yet: the exploration '
                         'starts from the newest one')
        s = _replace(s, explorer=Explorer(home, p.explore_max_rotation,
                                          p.explore_max_translation, p.explore_seed,
                                          p.explore_home_every), explore_view=None)
    elif s.motion_done is not None:
        if now - s.motion_done < p.explore_dwell * 1e9:
            return _hold(s, p, out, 'settling')
        detail = _backoff(s, p, now)
        if detail:
            return _hold(s, p, out, 'backoff', detail)
        if s.features is None or not _fresh(s.features[0], i):
            return _hold(s, p, out, 'stale_features' if s.features else 'no_features')
        seen = frozenset(s.features[1])
        s = _replace(s, explorer=copy.deepcopy(s.explorer))
        if s.report.outcome in ('unreachable', 'rejected'):
            pass  # the arm did not move: nothing to learn about the motion's size
        elif s.explorer.last_was_home:
            s = _replace(s, explore_view=seen)
        elif s.explore_view is not None:
            s.explorer.report(s.explore_view <= seen)
    else:
        s = _replace(s, explorer=copy.deepcopy(s.explorer))
    for _ in range(EXPLORE_DRAWS):
        goal = s.explorer.next_goal()
        if in_box(goal[:3, 3], p.workspace_min, p.workspace_max):
            return _hold(_send(s, out, goal, 'exploration', now), p, out, 'moving')
        out.log('warn', 'exploration goal at %s outside the workspace box %s..%s refused'
                % (np.round(goal[:3, 3], 3).tolist(), list(p.workspace_min),
                   list(p.workspace_max)), 'workspace refused')
    return _hold(s, p, out, 'workspace', 'the last %d exploration goals lay outside the '
                 'workspace box' % EXPLORE_DRAWS)


def _servo(s, i, out):
    p, now = i.params, i.now
    if s.goal is None:
        return _hold(s, p, out, 'no_goal')
    if s.features is None:
        return _hold(s, p, out, 'no_features')
    if not _fresh(s.features[0], i):
        return _hold(s, p, out, 'stale_features', 'newest features are %.3f s old'
                     % ((now - s.features[0]) / 1e9))
    after = -1 if s.motion_done is None else s.motion_done + int(p.settle_time * 1e9)
    s, held = _check_converged(s, p, out, after)
    if held:
        return s
    if s.parameters is None or not _fresh(s.parameters[0], i):
        return _hold(s, p, out, 'no_parameters')
    stamp, table = s.parameters
    if stamp <= after:
        return _hold(s, p, out, 'settling')
    detail = _backoff(s, p, now)
    if detail:
        return _hold(s, p, out, 'backoff', detail)
    pose, status = i.hand_pose
    if pose is None:
        return _hold(s, p, out, 'pose_wait' if status == 'wait' else 'no_pose',
                     'no hand pose at %d ns (%s)' % (stamp, status))
    return _servo_step(s, p, out, now, pose)


def _servo_step(s, p, out, now, pose):
    """Solve for the step (Sec. VI) from the hand ``pose`` (4, 4); send it, or hold."""
    stamp, table = s.parameters
    # Parameters of the newest features' frame carry those features' states (the learner
    # copies them): the stop rule's verdict on the features is theirs.
    verdict = _verdict(s, p) if s.features and s.features[0] == stamp else None
    result = servo_step(pose, table, s.goal, p.tolerance, p.confidence_threshold,
                        p.max_translation, p.max_rotation, p.min_targets, p.loss,
                        p.robust_scale, p.outlier_threshold, verdict)
    s = _replace(s, report=_replace(s.report, error=result.error, residual=result.residual,
                                    scale=result.scale, targets=result.targets,
                                    outliers=result.outliers, inliers=len(result.inliers)))
    if result.hold == 'converged':
        return _enter_converged(s, p, out, {k: table[k][0] for k in result.inliers},
                                result.detail)
    if result.hold:
        return _hold(s, p, out, result.hold, result.detail)
    # servo_step checked the pose and made the goal from it: no checks again.
    goal, clamped = clamp_to_workspace(pose, result.goal_pose, p.workspace_min,
                                       p.workspace_max, p.max_translation, p.max_rotation,
                                       False)
    if clamped:
        D = np.linalg.solve(pose, goal)
        if np.linalg.norm(D[:3, 3]) < 1e-4 and rotation_angle(D[:3, :3]) < 1e-4:
            return _hold(s, p, out, 'workspace', 'the step leads out of the workspace box '
                         '%s..%s' % (list(p.workspace_min), list(p.workspace_max)))
        out.log('warn', 'servo goal clamped into the workspace box', 'workspace clamped')
    s = _send(_replace(s, iteration=s.iteration + 1), out, goal, 'servo', now)
    out.values['prediction'] = Prediction(stamp, table, pose, goal)
    return _hold(s, p, out, 'moving')


def _check_converged(s, p, out, after):
    """Return the state and whether it holds 'converged' (the features stay where they were).

    Entered from features taken after the last motion (``after``, ns) that
    meet the stop rule (or from the control step's verdict); left when the
    inliers' features move away by more than ``tolerance``.
    """
    stamp, features = s.features
    if s.converged is not None:
        if not moved_away(features, s.converged.reference, s.converged.inliers, p.tolerance):
            detail = s.report.detail if s.report.hold == 'converged' else ''
            return _hold(s, p, out, 'converged', detail), True
        out.log('info', 'the features moved away from the converged view by more than %g px: '
                'servoing again' % p.tolerance)
        return _replace(s, converged=None, phase=Phase.HOLDING), False
    if stamp <= after:
        return s, False
    verdict = _verdict(s, p)
    if not verdict.converged:
        return s, False
    s = _replace(s, report=_replace(s.report, error=verdict.error, outliers=verdict.outliers,
                                    inliers=len(verdict.inliers), targets=0))
    return _enter_converged(s, p, out, {k: features[k] for k in verdict.inliers},
                            converged_detail(verdict, p.tolerance)), True


def _rule(p):
    """Return the stop rule's settings in ``p``: tolerance, outlier threshold, min targets."""
    return p.tolerance, p.outlier_threshold, p.min_targets


def _verdict(s, p):
    """Return :func:`convergence` of the newest features and the goal under ``p``'s rule.

    The verdict decided when the features came (``s.verdict``) if it was for
    these features and goal (the same objects) and the same rule.
    """
    features, rule = s.features[1], _rule(p)
    held = s.verdict
    if held is not None and held[0] is features and held[1] is s.goal and held[2] == rule:
        return held[3]
    return convergence(features, s.goal, *rule)


def _enter_converged(s, p, out, reference, detail):
    view = ConvergedView({k: np.asarray(v, float).copy() for k, v in reference.items()},
                         tuple(reference))
    out.log('info', 'converged after %d steps: %s' % (s.iteration, detail))
    return _hold(_replace(s, converged=view), p, out, 'converged', detail)


# -- status -----------------------------------------------------------------------------------

def status_values(s, mode):
    """Return the :class:`Status` of state ``s`` in ``mode`` (the parameter)."""
    r = s.report
    state = STATUS_STATES.get(r.hold, 'holding')
    explorer = s.explorer
    values = {
        'mode': mode, 'state': state, 'hold': r.hold, 'reason': r.detail,
        'image_error_px': '%.4f' % r.error, 'iteration': s.iteration,
        'residual_px': '%.4f' % r.residual, 'step_scale': '%.3f' % r.scale,
        'targets': r.targets, 'goal_targets': len(s.goal or ()),
        'inliers': r.inliers, 'outliers': format_outliers(r.outliers),
        'last_motion': r.outcome, 'last_motion_reason': r.outcome_reason,
        'refused_in_a_row': s.failures,
        'explore_motions': explorer.count if explorer else 0,
        'explore_rejected': explorer.rejected if explorer else 0,
    }
    return Status(state, state == 'holding' and r.hold not in WAIT_HOLDS, values)
