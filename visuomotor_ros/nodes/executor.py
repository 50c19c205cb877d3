"""The executor the nodes spin in: rclpy's single-threaded one, its callbacks called directly.

rclpy's :class:`~rclpy.executors.SingleThreadedExecutor` hands every ready
callback over as a :class:`~rclpy.task.Task` wrapping a coroutine, through a
generator that checks every waitable of every node (each publisher and
subscription brings its QoS event handlers), and triggers its own guard
condition after each take, so that it builds and waits on its wait set twice
per message. On a message that a node answers at once (the learner's
parameters, the servo's goal) all of that lies between the arrival and the
answer. :class:`DirectExecutor` waits on the same entities and, for a ready
subscription, timer, guard condition or service with a plain function
callback, takes the message (or request) and calls the callback directly, in
rclpy's order (per node: timers, subscriptions, guard conditions, clients,
services); everything else (clients' responses, waitables such as the QoS
event handlers, coroutine callbacks, tasks and futures' done callbacks) goes
through rclpy's own handlers, as in its executor. Only :meth:`spin` waits
this way; ``spin_once`` and ``spin_until_future_complete`` are rclpy's.
"""

from contextlib import ExitStack
import inspect

from rclpy.exceptions import InvalidHandle
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.subscription import Subscription

#: The entity kinds of a node, in the wait set's order of counts, and the wait set's name.
KINDS = (('subscriptions', 'subscription'), ('guards', 'guard_condition'), ('timers', 'timer'),
         ('clients', 'client'), ('services', 'service'))


class DirectExecutor(SingleThreadedExecutor):
    """A single-threaded executor whose :meth:`spin` calls plain callbacks directly.

    The same entities are waited on as by rclpy's executor (those of every
    node added that ``can_execute``, the executor's guard conditions); the
    same exceptions end :meth:`spin`: a callback's own, and
    ``ExternalShutdownException`` once the context is shut down. The entities
    and the wait set are gathered again only when something changed: the
    executor's guard condition fired (rclpy triggers it when a node or an
    entity is added or destroyed, when a task is created, after each of its
    own handlers), a task or one of rclpy's handlers ran, or one entity can no
    longer be waited on (a callback destroyed it). Meanwhile their
    handles stay in use (rclpy defers destroying them), released by this
    thread once it gathers again or stops.
    """

    def __init__(self, *, context=None):
        super().__init__(context=context)
        self._held = None  # the gathered entities: (stack, waited, waitables, own, wait set)

    def spin(self):
        """Execute callbacks until the executor or its context is shut down."""
        try:
            while self._context.ok() and not self._is_shutdown:
                self.wait_and_call()
        finally:
            self._release()

    def _release(self):
        """Release the handles of the gathered entities (on this executor's thread)."""
        held, self._held = self._held, None
        if held is not None:
            held[0].close()

    def _gather(self, nodes):
        """Enter the handles of the entities to wait on; make the wait set (``self._held``)."""
        self._release()
        stack = ExitStack()
        waited = {kind: [] for kind, _ in KINDS}
        waitables = []  # (waitable, node)
        for node in nodes:
            for kind, _ in KINDS:
                waited[kind] += _entered(stack, getattr(node, kind), self.can_execute)
            waitables += [(w, node) for w in _entered(stack, node.waitables,
                                                      self.can_execute, False)]
        own = _entered(stack, (self._guard, self._sigint_gc), lambda gc: gc is not None)
        stack.enter_context(self._context.handle)
        counts = [len(waited[kind]) for kind, _ in KINDS] + [0]
        counts[1] += len(own)
        for waitable, _ in waitables:
            extra = waitable.get_num_entities()
            for k, n in enumerate((extra.num_subscriptions, extra.num_guard_conditions,
                                   extra.num_timers, extra.num_clients, extra.num_services,
                                   extra.num_events)):
                counts[k] += n
        self._held = (stack, waited, waitables, own,
                      _rclpy.WaitSet(*counts, self._context.handle))

    def wait_and_call(self, timeout_ns=-1):
        """Run the tasks in progress, wait (``timeout_ns``, -1: forever), call what is ready.

        Returns the number of callbacks and handlers run.
        """
        nodes = self.get_nodes()
        ran = self._run_tasks(nodes)
        if ran or self._held is None:
            self._gather(nodes)
        try:
            self._fill()
        except InvalidHandle:
            # An entity gathered was destroyed since (by a callback, on this thread: its
            # destruction is deferred while held, but it can no longer be waited on).
            self._gather(nodes)
            self._fill()
        _, waited, waitables, own, wait_set = self._held
        wait_set.wait(timeout_ns)
        if self._is_shutdown:
            self._release()
            return ran
        if not self._context.ok():
            self._release()
            raise ExternalShutdownException()
        ready = {kind: set(wait_set.get_ready_entities(name)) for kind, name in KINDS}
        # The executor's own guard condition (first of own) fired: something changed.
        stale = any(gc.handle.pointer in ready['guards'] for gc in own[:1])
        for node in nodes:  # the nodes' own callbacks first: they answer messages
            done, handled = self._call_ready(node, waited, ready)
            ran, stale = ran + done, stale or handled
        for waitable, node in waitables:
            if waitable.is_ready(wait_set):
                ran -= self._handle(waitable, node, self._take_waitable)
                stale = True
        if stale:
            self._release()  # gathered again before the next wait
        return ran

    def _fill(self):
        """Put the gathered entities in the wait set (``InvalidHandle``: one was destroyed)."""
        _, waited, waitables, own, wait_set = self._held
        wait_set.clear_entities()
        for sub in waited['subscriptions']:
            wait_set.add_subscription(sub.handle)
        for gc in waited['guards'] + own:
            wait_set.add_guard_condition(gc.handle)
        for tmr in waited['timers']:
            wait_set.add_timer(tmr.handle)
        for client in waited['clients']:
            wait_set.add_client(client.handle)
        for srv in waited['services']:
            wait_set.add_service(srv.handle)
        for waitable, _ in waitables:
            waitable.add_to_wait_set(wait_set)

    def _call_ready(self, node, waited, ready):
        """Call ``node``'s ready callbacks (of the entities waited on).

        Returns how many ran, and whether one of them went through rclpy's
        handlers (the entities must then be gathered again).
        """
        ran, handled = 0, False
        calls = (('timers', self._timer), ('subscriptions', self._subscription),
                 ('guards', self._guard_condition), ('clients', self._client),
                 ('services', self._service))
        for kind, call in calls:
            pointers = ready[kind]
            if not pointers:
                continue
            for entity in list(getattr(node, kind)):  # a callback may add or destroy some
                if entity.handle.pointer in pointers and entity in waited[kind]:
                    done = call(entity, node)
                    ran += abs(done)
                    handled = handled or done < 0
        return ran, handled

    def _run_tasks(self, nodes):
        """Run or resume the tasks in progress (rclpy's order: newest first); return how many."""
        with self._tasks_lock:
            tasks = list(self._tasks)
        if not tasks:
            return 0
        ran = 0
        for task, entity, node in reversed(tasks):
            if not task.executing() and not task.done() and (node is None or node in nodes):
                task()
                ran += 1
                if task.exception() is not None:
                    raise task.exception()
        with self._tasks_lock:
            self._tasks = [t for t in self._tasks if not (t[0].done() or t[0].cancelled())]
        return ran

    def _handle(self, entity, node, take):
        """Run ``entity``'s work through rclpy's own handler (a task); return -1 (one, rclpy's)."""
        handler = self._make_handler(entity, node, take)
        handler()
        if handler.exception() is not None:
            raise handler.exception()
        return -1

    def _subscription(self, sub, node):
        if inspect.iscoroutinefunction(sub.callback):
            return self._handle(sub, node, self._take_subscription)
        with self._work_tracker:
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:
                return 0
            if taken is None:
                return 0
            if sub._callback_type is Subscription.CallbackType.MessageOnly:
                sub.callback(taken[0])
            else:
                sub.callback(*taken)
        return 1

    def _timer(self, tmr, node):
        if not tmr.handle.is_timer_ready():
            return 0  # (rclpy's check: a cancelled timer may be reported ready)
        if inspect.iscoroutinefunction(tmr.callback):
            return self._handle(tmr, node, self._take_timer)
        with self._work_tracker:
            try:
                with tmr.handle:
                    tmr.handle.call_timer()
            except InvalidHandle:
                return 0
            tmr.callback()
        return 1

    def _guard_condition(self, gc, node):
        if gc.callback is None:
            return 0
        if inspect.iscoroutinefunction(gc.callback):
            return self._handle(gc, node, self._take_guard_condition)
        with self._work_tracker:
            gc.callback()
        return 1

    def _client(self, client, node):
        return self._handle(client, node, self._take_client)  # a future to complete: rclpy's

    def _service(self, srv, node):
        if inspect.iscoroutinefunction(srv.callback):
            return self._handle(srv, node, self._take_service)
        with self._work_tracker:
            try:
                with srv.handle:
                    request, header = srv.handle.service_take_request(srv.srv_type.Request)
            except InvalidHandle:
                return 0
            if header is None:
                return 0
            srv.send_response(srv.callback(request, srv.srv_type.Response()), header)
        return 1


def _entered(stack, entities, wanted, handles=True):
    """Return the ``wanted`` entities whose handle (or themselves) ``stack`` could enter.

    An entity destroyed meanwhile raises ``InvalidHandle`` on entering and is left out.
    """
    valid = []
    for entity in entities:
        if not wanted(entity):
            continue
        try:
            stack.enter_context(entity.handle if handles else entity)
        except InvalidHandle:
            continue
        valid.append(entity)
    return valid
