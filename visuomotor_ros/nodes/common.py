"""Helpers shared by the package's nodes: parameter specs, rate-limited logs, ``main``.

Parameters: one declarative spec per node, in the spirit of PickNik's
generate_parameter_library. The spec is a frozen dataclass whose fields are
made by :func:`param` (description, range, read-only or live, choices, the
check of one value); the checks of combinations sit beside it, as pure
functions ``check(values) -> str`` in the class attribute ``combinations``
(``{what must hold: check}``; the docs print what must hold under the table).
A node declares it with :meth:`SpecParameters.declare_spec`: every
parameter is declared once with its ``ParameterDescriptor``, the values at
start-up and every proposed change go through the same checks
(:func:`refusal`), and every refused change (by rclpy or by the checks) is
logged and counted as ``parameters_refused``::

    def gain_below_rate(values):
        return '' if values.gain < values.rate else 'gain must stay below rate'

    @dataclass(frozen=True)
    class MyParams:
        rate: float = param(30.0, 'loop rate (Hz)', 1.0, 100.0)
        mode: str = param('fast', 'how to run', choices=('fast', 'slow'))
        gain: float = param(0.5, 'controller gain', 0.0, 1.0, read_only=False)

        combinations: ClassVar[dict] = {'gain < rate': gain_below_rate}

    class MyNode(SpecParameters, Node):
        def __init__(self, **kwargs):
            super().__init__('my_node', **kwargs)
            self.log = RateLimitedLogger(self)
            self.params = self.declare_spec(MyParams)
            self.add_post_set_parameters_callback(
                lambda changed: setattr(self, 'params', updated(self.params, changed)))

    def main(args=None):
        run(MyNode, args)

Everything but the declaration and the mix-in is pure (no node needed).
Other helpers take a ``node`` argument rather than subclassing ``Node``.
"""

import array
from dataclasses import dataclass, field, fields, replace
import os
import signal
import sys
import threading
import time

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter

from visuomotor_ros.nodes.executor import DirectExecutor
from visuomotor_ros.servoing import check_box

#: Element types of array parameters, for declaring an empty default.
_ARRAY_TYPES = {float: Parameter.Type.DOUBLE_ARRAY, int: Parameter.Type.INTEGER_ARRAY,
                str: Parameter.Type.STRING_ARRAY, bool: Parameter.Type.BOOL_ARRAY}
#: The counter (kind of the rate-limited log) of refused parameter changes, in every node.
PARAMETERS_REFUSED = 'parameters_refused'


@dataclass(frozen=True)
class ParamSpec:
    """What a parameter's descriptor says, besides its name and default.

    Attributes
    ----------
    description : str
    low, high : float or int, optional
        Inclusive range of a scalar number (rclpy enforces it).
    read_only : bool
        Structural settings are read-only (set at start-up only); False: live.
    constraints : str
        Free text for ``additional_constraints``.
    choices : tuple of str, optional
        Allowed values of a string parameter (checked by this module).
    check : callable, optional
        ``check(value) -> str``: '' if ``value`` is acceptable, else why not.
    element : type
        Element type of an array parameter (needed when its default is empty).
    """

    description: str
    low: object = None
    high: object = None
    read_only: bool = True
    constraints: str = ''
    choices: tuple = None
    check: object = None
    element: type = float


def param(default, description, low=None, high=None, read_only=True, constraints='',
          choices=None, check=None, element=float):
    """Return a dataclass field declaring a parameter (see :class:`ParamSpec`).

    Array parameters take a tuple default (the dataclass holds tuples).
    """
    spec = ParamSpec(description, low, high, read_only, constraints,
                     tuple(choices) if choices is not None else None, check, element)
    return field(default=default, metadata={'param': spec})


def param_spec(item):
    """Return the :class:`ParamSpec` of a dataclass field made by :func:`param`."""
    return item.metadata['param']


def live_names(spec_class):
    """Return the names of the parameters of ``spec_class`` that may change at run time."""
    return {item.name for item in fields(spec_class) if not param_spec(item).read_only}


def descriptor(item):
    """Return the ``ParameterDescriptor`` of a dataclass field made by :func:`param`."""
    spec = param_spec(item)
    result = ParameterDescriptor(name=item.name, description=spec.description,
                                 read_only=spec.read_only)
    if spec.low is not None and isinstance(item.default, float):
        result.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                          to_value=float(spec.high))]
    elif spec.low is not None and isinstance(item.default, int) \
            and not isinstance(item.default, bool):
        result.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                             step=1)]
    constraints = [spec.constraints] if spec.constraints else []
    if spec.choices is not None:
        constraints.append('one of: ' + ', '.join(spec.choices))
    result.additional_constraints = '; '.join(constraints)
    return result


def _type_refusal(name, default, value):
    """Return '' if ``value`` has the type of ``default``, else a message."""
    if isinstance(default, tuple):
        # (the parameter services give an array.array for a double or integer array)
        if not isinstance(value, (list, tuple, array.array)):
            return '%s must be a list, got %r' % (name, value)
    elif isinstance(default, (bool, str)):
        if not isinstance(value, type(default)):
            return '%s must be a %s, got %r' % (name, type(default).__name__, value)
    elif isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(default, int) and not isinstance(value, int)):
            return '%s must be a%s, got %r' % (
                name, 'n integer' if isinstance(default, int) else ' number', value)
    return ''


def check_value(item, value):
    """Return '' if ``value`` suits the parameter of field ``item``, else a message.

    Checks the type, the range, the choices and the spec's own ``check``
    (rclpy checks type and range too; this gives the same answer with the
    parameter's name in it, also for values it never sees, e.g. in tests).
    """
    spec, name, default = param_spec(item), item.name, item.default
    reason = _type_refusal(name, default, value)
    if reason:
        return reason
    if isinstance(default, (int, float)) and not isinstance(default, bool) \
            and spec.low is not None and not spec.low <= value <= spec.high:
        return '%s must be in [%s, %s], got %r' % (name, spec.low, spec.high, value)
    if spec.choices is not None and value not in spec.choices:
        return '%s must be one of %s, got %r' % (name, ', '.join(spec.choices), value)
    if spec.check is not None:
        reason = spec.check(tuple(value) if isinstance(default, tuple) else value)
        if reason:
            return '%s: %s' % (name, reason)
    return ''


def combination_refusal(values):
    """Return why the parameter values ``values`` do not fit together ('' if they do).

    Runs the checks of combinations of their spec (the class attribute
    ``combinations``: ``{what must hold: check}``, pure functions
    ``check(values) -> str``), in order.
    """
    for check in getattr(type(values), 'combinations', {}).values():
        reason = check(values)
        if reason:
            return reason
    return ''


def refusal_from(*builders):
    """Return a check of combinations: '' if every ``builder(values)`` succeeds, else why not.

    For values that a constructor checks together (e.g. a settings dataclass
    of the core): the check returns the message of the ``ValueError`` (or
    ``TypeError``) the first failing builder raises.
    """
    def check(values):
        for build in builders:
            try:
                build(values)
            except (ValueError, TypeError) as error:
                return str(error)
        return ''
    return check


def updated(values, parameters):
    """Return the params dataclass ``values`` with ``parameters`` (name, value) applied.

    Names outside the spec (e.g. ``use_sim_time``) are ignored.
    """
    names = {item.name: item for item in fields(values)}
    changes = {p.name: tuple(p.value) if isinstance(names[p.name].default, tuple) else p.value
               for p in parameters if p.name in names}
    return replace(values, **changes) if changes else values


def refusal(values, parameters):
    """Return why a proposed change must be refused ('' if it is acceptable).

    Pure: the on-set answer of every node. Each value as :func:`check_value`
    checks it, then the values as they would be after the change as
    :func:`combination_refusal` checks them.

    Parameters
    ----------
    values : dataclass
        The current values (an instance of the node's spec).
    parameters : iterable
        The proposed change: objects with ``name`` and ``value`` (e.g.
        ``rclpy.parameter.Parameter``); names outside the spec are left to rclpy.
    """
    parameters = list(parameters)
    by_name = {item.name: item for item in fields(values)}
    for parameter in parameters:
        item = by_name.get(parameter.name)
        if item is not None:
            reason = check_value(item, parameter.value)
            if reason:
                return reason
    return combination_refusal(updated(values, parameters))


def declare_params(node, spec_class):
    """Declare every parameter of ``spec_class`` on ``node``; return an instance of the values.

    Each is declared once, with its descriptor; overrides (command line,
    YAML, ``parameter_overrides``) are checked by rclpy (type, range), by
    :func:`check_value` (choices, the spec's check) and, all together, by
    :func:`combination_refusal`.

    Raises
    ------
    rclpy.exceptions.ParameterException
        If rclpy refuses an override (out of range, wrong type).
    ValueError
        If a value fails :func:`check_value`, or the values do not fit together.
    """
    values = {}
    for item in fields(spec_class):
        default = item.default
        if isinstance(default, tuple):
            initial = list(default) if default else _ARRAY_TYPES[param_spec(item).element]
        else:
            initial = default
        value = node.declare_parameter(item.name, initial, descriptor(item)).value
        if isinstance(default, tuple):
            value = tuple(value) if value is not None else ()
        reason = check_value(item, value)
        if reason:
            raise ValueError(reason)
        values[item.name] = value
    values = spec_class(**values)
    reason = combination_refusal(values)
    if reason:
        raise ValueError(reason)
    return values


def workspace_refusal(values):
    """Return why the workspace box of ``values`` is invalid ('' if valid): a combination.

    ``values.workspace_min`` must lie below ``values.workspace_max`` (3 finite values each).
    """
    reason = check_box(values.workspace_min, values.workspace_max)
    return 'workspace: ' + reason if reason else ''


class SpecParameters:
    """Mix-in for an ``rclpy`` node whose parameters come from one spec (see the module).

    :meth:`declare_spec` declares them and registers :func:`refusal` of
    ``self.params`` as the on-set callback. Every refused change
    (``set_parameters``, ``set_parameters_atomically``: the parameter
    services' path), whether by rclpy (type, range, read-only) or by the
    spec's checks, is logged and counted by ``self.log`` (a
    :class:`RateLimitedLogger`) as :data:`PARAMETERS_REFUSED`: observed on the
    result, so each refusal is counted once, whoever refused it.
    """

    def declare_spec(self, spec_class):
        """Declare ``spec_class`` (:func:`declare_params`); validate changes; return the values."""
        values = declare_params(self, spec_class)
        self.add_on_set_parameters_callback(self._validate_change)
        return values

    def _validate_change(self, parameters):
        reason = refusal(self.params, parameters)
        return SetParametersResult(successful=not reason, reason=reason)

    def set_parameters(self, parameter_list):
        """Set parameters one by one (see ``Node.set_parameters``); count the refusals."""
        results = super().set_parameters(parameter_list)
        for parameter, result in zip(parameter_list, results):
            self._count_refusal([parameter], result)
        return results

    def set_parameters_atomically(self, parameter_list):
        """Set parameters at once (see ``Node.set_parameters_atomically``); count a refusal."""
        result = super().set_parameters_atomically(parameter_list)
        self._count_refusal(parameter_list, result)
        return result

    def _count_refusal(self, parameters, result):
        if not result.successful:
            self.log.warn(PARAMETERS_REFUSED, 'parameter change %s refused: %s' % (
                ', '.join(q.name for q in parameters), result.reason))


class Worker:
    """Runs a node's deferred work, one job at a time, on its own thread at a lower priority.

    The executor thread hands a job over (:meth:`submit`) and is free to
    take the next message; before it touches what the job touches it calls
    :meth:`wait`, which returns once the job is done. The thread's niceness
    is its creator's plus ``niceness`` (Linux keeps one per thread; raising
    it needs no privilege), so while it works the other processes' woken
    threads take the CPU first. An exception a job raises is raised again
    by the next :meth:`wait` or :meth:`submit`, in the caller's thread.

    Parameters
    ----------
    name : str
        The thread's name.
    niceness : int
        Added to the creator's niceness (capped at 19); 0: the same priority.
    done : callable, optional
        Called on the worker thread after each job, once :attr:`busy` is
        False (e.g. a guard condition's ``trigger``: the executor then takes
        up what waited for the job).
    """

    def __init__(self, name, niceness, done=None):
        self._condition = threading.Condition()
        self._job = None       # (function, args) from submit until it has run
        self._error = None
        self._closing = False
        self.niceness = None   # the thread's niceness once it runs (None: not known)
        self._requested = niceness
        self._done = done
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, function, *args):
        """Run ``function(*args)`` on the thread once the job before it is done."""
        with self._condition:
            self._wait_locked()
            if self._closing:
                raise RuntimeError('the worker is closed')
            self._job = (function, args)
            self._condition.notify_all()

    @property
    def busy(self):
        """True from a job's :meth:`submit` until it has run."""
        return self._job is not None

    def wait(self):
        """Return once no job is pending; raise what the last job raised."""
        with self._condition:
            self._wait_locked()

    def close(self):
        """Wait for the pending job, stop the thread; return what a job raised last (or None)."""
        with self._condition:
            while self._job is not None:
                self._condition.wait()
            self._closing = True
            error, self._error = self._error, None
            self._condition.notify_all()
        self._thread.join()
        return error

    def _wait_locked(self):
        while self._job is not None:
            self._condition.wait()
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _loop(self):
        self.niceness = lower_priority(self._requested)
        while True:
            with self._condition:
                while self._job is None and not self._closing:
                    self._condition.wait()
                if self._job is None:
                    return
                function, args = self._job
            try:
                function(*args)
            except BaseException as error:  # raised again in the caller's thread
                self._error = error
            with self._condition:
                self._job = None
                self._condition.notify_all()
            if self._done is not None:
                try:
                    self._done()
                except BaseException as error:  # the thread lives on for the next job
                    self._error = error


def lower_priority(niceness):
    """Add ``niceness`` to the calling thread's niceness (at most 19); return the new one.

    Returns None where threads have no niceness of their own (not Linux) or
    the change is refused; the thread then keeps its priority.
    """
    if not sys.platform.startswith('linux'):
        return None  # elsewhere PRIO_PROCESS names the whole process
    thread = threading.get_native_id()
    try:
        if niceness <= 0:
            return os.getpriority(os.PRIO_PROCESS, thread)
        target = min(19, os.getpriority(os.PRIO_PROCESS, thread) + niceness)
        os.setpriority(os.PRIO_PROCESS, thread, target)
        return os.getpriority(os.PRIO_PROCESS, thread)
    except OSError:
        return None


class RateLimitedLogger:
    """Log each kind of warning at most once per ``period`` seconds; count all of them.

    ``counts[kind]`` is the number of events of each kind (logged or not): the
    counter of rejected inputs a node keeps. ``logged[kind]`` counts the lines
    written and ``lines[kind]`` holds the last one.

    Parameters
    ----------
    node : rclpy.node.Node
        Whose logger to use.
    period : float
        Seconds between two lines of the same kind (steady time, not the ROS clock:
        rate limiting concerns the reader of the log).
    clock : callable, optional
        Returns the steady time in seconds (default ``time.monotonic``).
    """

    def __init__(self, node, period=1.0, clock=time.monotonic):
        self.logger, self.period, self.clock = node.get_logger(), float(period), clock
        self.counts, self._last, self._suppressed = {}, {}, {}
        self.logged, self.lines = {}, {}

    def warn(self, kind, text, now=None):
        """Count an event of ``kind``; log ``text`` unless ``kind`` was logged < period ago.

        Returns whether a line was logged; the line says how many of the kind
        were suppressed since the last one and how many occurred in all.
        """
        line = self._count(kind, text, now)
        if line:
            self.logger.warning(line)
        return bool(line)

    def info(self, kind, text, now=None):
        """As :meth:`warn` at level info: a counted event of normal operation (a wait)."""
        line = self._count(kind, text, now)
        if line:  # (rclpy wants one severity per call site: a line of its own)
            self.logger.info(line)
        return bool(line)

    def _count(self, kind, text, now):
        """Count the event; return the line to log ('' while ``kind`` is rate-limited)."""
        now = self.clock() if now is None else now
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if now - self._last.get(kind, -float('inf')) < self.period:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return ''
        suppressed = self._suppressed.pop(kind, 0)
        self._last[kind] = now
        extra = ' (%d similar suppressed; %d %s in all)' % (
            suppressed, self.counts[kind], kind) if suppressed else ''
        self.logged[kind] = self.logged.get(kind, 0) + 1
        self.lines[kind] = text + extra
        return text + extra

    def total(self, prefix):
        """Return the number of events of every kind starting with ``prefix``."""
        return sum(n for kind, n in self.counts.items() if kind.startswith(prefix))


class TimeGuard:
    """Notices time jumping backwards: in message stamps and in the node's clock.

    A simulation restarted (the bridge's ``/clock`` starting again from 0)
    makes every buffer keyed by stamps void. The guard calls ``on_jump(reason)``
    when the node's ROS clock jumps back by more than ``threshold`` (rclpy's
    jump callback, with ``use_sim_time``), or when a message stamp lies more
    than ``threshold`` before the newest stamp seen on the same stream (also
    without sim time). Streams are compared with themselves only: one input
    lagging behind another (features behind joint states) is no jump.

    Parameters
    ----------
    node : rclpy.node.Node
    threshold : float
        Seconds; smaller steps back are out-of-order messages, not jumps.
    on_jump : callable
        ``on_jump(reason)``; ``reason`` is 'clock' or 'stamps'.
    """

    def __init__(self, node, threshold, on_jump):
        self.node, self.on_jump = node, on_jump
        self.threshold = int(round(threshold * 1e9))
        self.newest = {}  # stream -> newest stamp (ns)
        self.jumps = 0
        self._handle = node.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-self.threshold),
                          on_clock_change=False), post_callback=self._on_clock_jump)

    def _on_clock_jump(self, jump):
        if jump.delta.nanoseconds < 0:
            self._jump('clock')

    def _jump(self, reason):
        self.jumps += 1
        self.newest.clear()
        self.on_jump(reason)

    def check(self, stamp, stream=''):
        """Return 'ok', 'jump' (a jump back, ``on_jump`` called) or 'future' for a stamp (ns).

        ``stream`` names the input (e.g. 'features', 'poses') the stamp belongs to.

        'future': with the simulated clock running, the stamp lies more than
        ``threshold`` ahead of it (e.g. a message sent before a simulation
        reset, arriving after it); the caller refuses it.
        """
        clock = self.node.get_clock()
        if clock.ros_time_is_active:
            now = clock.now().nanoseconds
            if now > 0 and stamp > now + self.threshold:
                return 'future'
        newest = self.newest.get(stream)
        if newest is not None and stamp < newest - self.threshold:
            self._jump('stamps')
            self.newest[stream] = stamp
            return 'jump'
        self.newest[stream] = stamp if newest is None else max(newest, stamp)
        return 'ok'

    def destroy(self):
        """Unregister the clock's jump callback."""
        if self._handle is not None:
            self._handle.unregister()
            self._handle = None


def run(node_factory, args=None):
    """Run the node ``node_factory()`` until SIGINT: the jazzy ``main()`` idiom.

    The node spins in a :class:`~visuomotor_ros.nodes.executor.DirectExecutor`
    (rclpy's single-threaded executor, its plain callbacks called directly).

    A node refusing its parameters at start-up (``ParameterException`` or
    ``ValueError`` from its constructor) prints why and exits with code 2.
    SIGINT and an external shutdown end the spin quietly (exit code 0); an
    error raised once SIGINT has arrived or while the context is shutting
    down (a publish or a message take interrupted by SIGINT) is not
    reported. SIGINT never raises ``KeyboardInterrupt`` here: Python's
    handler only notes it (installed before ``rclpy.init``, whose own handler
    shuts the context down and then calls it), so no ``KeyboardInterrupt``
    can surface in the middle of an rclpy call as an unrelated
    ``RuntimeError``.

    Parameters
    ----------
    node_factory : callable
        Returns the node (e.g. the Node subclass).
    args : list of str, optional
        Command-line arguments for ``rclpy.init``.

    The node leaves the environment alone: DDS discovery
    (``ROS_AUTOMATIC_DISCOVERY_RANGE``, ``ROS_DOMAIN_ID``) is the deployment's
    choice (the Makefile, the tests, the demo and the scripts keep it on
    loopback; a robot whose nodes run on two machines needs the subnet).
    """
    interrupted = []
    signal.signal(signal.SIGINT, lambda number, frame: interrupted.append(number))
    rclpy.init(args=args)
    try:
        node = node_factory()
    except (ParameterException, ValueError) as error:
        name = getattr(node_factory, '__name__', 'node')
        sys.stderr.write('%s: refused to start: %s\n' % (name, error))
        rclpy.try_shutdown()
        sys.exit(2)
    executor = DirectExecutor(context=node.context)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if node.context.ok() and not interrupted:
            raise
    finally:
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
