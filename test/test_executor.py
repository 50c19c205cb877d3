"""The nodes' executor (DirectExecutor): rclpy's entities, called directly, over real DDS.

Each test spins a real node in the executor on a thread and drives it from a
second node spun by rclpy's own executor: messages (taken raw and as
messages, with and without their info), a timer, a guard condition, a
service, a client's future, a coroutine callback (rclpy's handlers), an
entity created or destroyed while it spins, a callback's exception and both
ways to stop.
"""

import threading
import time

import pytest
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from std_msgs.msg import String
from std_srvs.srv import Trigger

from visuomotor_ros.nodes.executor import DirectExecutor

TIMEOUT = 10.0


@pytest.fixture
def graph():
    """Yield (context, node spun by a DirectExecutor, its executor, peer node); then stop."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('direct_executor_test', context=context)
    peer = rclpy.create_node('direct_executor_peer', context=context)
    executor = DirectExecutor(context=context)
    executor.add_node(node)
    peer_executor = SingleThreadedExecutor(context=context)
    peer_executor.add_node(peer)
    errors = []  # what ended the node's spin (the test that expects one looks at it)
    threads = [spin_in_thread(executor, errors), spin_in_thread(peer_executor, [])]
    yield context, node, executor, peer, errors, threads[0]
    executor.shutdown()
    peer_executor.shutdown()
    node.destroy_node()
    peer.destroy_node()
    rclpy.try_shutdown(context=context)
    for thread in threads:
        thread.join(TIMEOUT)


def spin_in_thread(executor, ended):
    """Spin ``executor`` on a thread; return it. ``ended`` gets what ended the spin, if raised.

    'external' for ``ExternalShutdownException`` (the context shut down), else the exception.
    """
    def spin():
        try:
            executor.spin()
        except ExternalShutdownException:
            ended.append('external')
        except Exception as error:
            ended.append(error)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    return thread


def wait_for(condition, what):
    deadline = time.monotonic() + TIMEOUT
    while not condition():
        assert time.monotonic() < deadline, 'timed out waiting for ' + what
        time.sleep(0.01)


def publish_until(publisher, message, condition, what):
    """Publish ``message`` every 50 ms until ``condition()`` (discovery takes a moment)."""
    deadline = time.monotonic() + TIMEOUT
    while not condition():
        assert time.monotonic() < deadline, 'timed out waiting for ' + what
        publisher.publish(message)
        time.sleep(0.05)


def test_subscriptions_raw_and_as_messages_with_and_without_their_info(graph):
    _, node, _, peer, errors, _ = graph
    got = {'message': [], 'raw': [], 'info': []}
    node.create_subscription(String, 'chatter', lambda m: got['message'].append(m.data), 10)
    node.create_subscription(String, 'chatter', lambda m: got['raw'].append(m), 10, raw=True)
    node.create_subscription(String, 'chatter', lambda m, info: got['info'].append(info), 10)
    publisher = peer.create_publisher(String, 'chatter', 10)
    publish_until(publisher, String(data='hello'), lambda: all(got.values()), 'the messages')
    assert set(got['message']) == {'hello'}
    assert all(isinstance(data, bytes) and b'hello' in data for data in got['raw'])
    assert all(info['publication_sequence_number'] > 0 for info in got['info'])
    assert errors == []


def test_timer_and_guard_condition_callbacks_run_on_the_executor_thread(graph):
    _, node, _, _, errors, thread = graph
    ticks, guarded = [], []
    node.create_timer(0.01, lambda: ticks.append(threading.current_thread()))
    guard = node.create_guard_condition(lambda: guarded.append(threading.current_thread()))
    wait_for(lambda: len(ticks) >= 5, 'five timer ticks')
    guard.trigger()
    wait_for(lambda: guarded, 'the guard condition')
    time.sleep(0.1)
    assert len(guarded) == 1, 'one call per trigger'
    assert set(ticks) | set(guarded) == {thread}
    assert errors == []


def test_a_service_answers_and_a_client_future_completes_in_the_executor(graph):
    _, node, _, peer, errors, _ = graph
    calls = []

    def answer(request, response):
        calls.append(request)
        response.success, response.message = True, 'answered'
        return response

    node.create_service(Trigger, 'direct_trigger', answer)
    peer.create_service(Trigger, 'peer_trigger', answer)
    # The peer calls the node's service; the node's client calls the peer's (its future is
    # completed by rclpy's handler in the DirectExecutor, its done callback run as a task).
    peer_client = peer.create_client(Trigger, 'direct_trigger')
    node_client = node.create_client(Trigger, 'peer_trigger')
    assert peer_client.wait_for_service(TIMEOUT) and node_client.wait_for_service(TIMEOUT)
    future = peer_client.call_async(Trigger.Request())
    wait_for(future.done, "the node's service")
    assert future.result().message == 'answered'
    done = []
    node_future = node_client.call_async(Trigger.Request())
    node_future.add_done_callback(lambda f: done.append(f.result().success))
    wait_for(lambda: done, "the node's client")
    assert done == [True] and len(calls) == 2
    assert errors == []


def test_coroutine_callbacks_and_entities_made_while_it_spins(graph):
    _, node, _, peer, errors, _ = graph
    got = []

    async def on_message(message):
        got.append(message.data)

    publisher = peer.create_publisher(String, 'later', 10)
    time.sleep(0.2)  # the executor is waiting already: the subscription comes after
    subscription = node.create_subscription(String, 'later', on_message, 10)
    publish_until(publisher, String(data='async'), lambda: got, 'the coroutine callback')
    node.destroy_subscription(subscription)
    count = len(got)
    for _ in range(5):
        publisher.publish(String(data='after'))
        time.sleep(0.05)
    assert 'after' not in got[count:], 'a destroyed subscription is not called'
    # A timer made now is waited on too.
    ticks = []
    node.create_timer(0.01, lambda: ticks.append(1))
    wait_for(lambda: len(ticks) >= 3, 'a timer made while spinning')
    assert errors == []


def test_an_exception_of_a_callback_ends_spin_with_it(graph):
    _, node, _, _, errors, thread = graph

    def fail():
        raise RuntimeError('callback failed')

    node.create_timer(0.01, fail)
    thread.join(TIMEOUT)
    assert not thread.is_alive()
    assert [str(e) for e in errors] == ['callback failed']


def test_shutdown_of_the_executor_or_of_the_context_ends_spin(graph):
    context, node, executor, _, errors, thread = graph
    node.create_timer(0.05, lambda: None)
    time.sleep(0.2)
    executor.shutdown()
    thread.join(TIMEOUT)
    assert not thread.is_alive(), 'executor.shutdown() ends spin'
    # A second executor ends with ExternalShutdownException when the context shuts down.
    second = DirectExecutor(context=context)
    other = rclpy.create_node('direct_executor_second', context=context)
    second.add_node(other)
    ended = []
    spinner = spin_in_thread(second, ended)
    time.sleep(0.2)
    rclpy.try_shutdown(context=context)
    spinner.join(TIMEOUT)
    assert ended == ['external']
    other.destroy_node()
    assert errors == []


def test_a_callback_destroying_a_subscription_with_event_handlers_does_not_end_spin(graph):
    """The gathered entities are reused between waits: one destroyed by a callback is left out.

    A subscription brings its QoS event handlers (waitables); destroyed on the
    executor's thread, in a callback, its handlers refuse to be added to the
    next wait set (``InvalidHandle``), so the executor gathers again first.
    """
    _, node, _, _, errors, thread = graph
    subscriptions = [node.create_subscription(String, 'gone_%d' % i, lambda m: None, 10)
                     for i in range(3)]
    assert all(node.waitables), 'the subscriptions brought their event handlers'
    ticks = []

    def tick():
        ticks.append(len(ticks))
        if subscriptions:
            node.destroy_subscription(subscriptions.pop())

    node.create_timer(0.01, tick)
    wait_for(lambda: len(ticks) >= 10 or not thread.is_alive(), 'ten timer ticks')
    assert errors == [] and thread.is_alive()
    assert subscriptions == [] and len(ticks) >= 10
