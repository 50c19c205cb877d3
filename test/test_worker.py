"""The nodes' Worker: one job at a time, in order, on its own thread, at a lower priority."""

import os
import sys
import threading
import time

import pytest

from visuomotor_ros.nodes.common import lower_priority, Worker

LINUX = sys.platform.startswith('linux')


def niceness_here():
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def test_jobs_run_in_order_one_at_a_time_on_the_worker_thread():
    worker = Worker('test', 0)
    seen, running = [], []
    caller = threading.get_ident()

    def job(k):
        running.append(k)
        assert len(running) == 1, 'two jobs at once'
        time.sleep(0.002 if k % 3 == 0 else 0.0)  # some jobs last past the next submit
        seen.append((k, threading.get_ident()))
        running.remove(k)

    for k in range(40):
        worker.submit(job, k)
    worker.wait()
    assert [k for k, _ in seen] == list(range(40)), 'every job, in order'
    assert {thread for _, thread in seen} - {caller} == {seen[0][1]}, 'one thread, not the caller'
    assert worker.close() is None


def test_wait_returns_only_once_the_job_has_run():
    worker = Worker('test', 0)
    release, done = threading.Event(), []

    def job():
        release.wait(5.0)
        done.append(True)

    worker.submit(job)
    threading.Timer(0.05, release.set).start()
    worker.wait()
    assert done == [True]
    worker.close()


def test_busy_until_the_job_has_run_then_done_is_called_on_the_worker_thread():
    release, calls = threading.Event(), []
    worker = Worker('test', 0, done=lambda: calls.append((worker.busy, threading.get_ident())))
    assert not worker.busy
    worker.submit(release.wait, 5.0)
    assert worker.busy, 'busy from submit on'
    release.set()
    worker.wait()
    assert not worker.busy
    deadline = time.monotonic() + 5.0
    while not calls and time.monotonic() < deadline:
        time.sleep(0.001)
    assert calls and calls[0][0] is False, 'done is called once the worker is no longer busy'
    assert calls[0][1] != threading.get_ident()
    worker.close()


def test_an_exception_of_done_is_raised_by_the_next_wait_and_the_thread_lives_on():
    def done():
        raise RuntimeError('guard condition gone')

    worker = Worker('test', 0, done=done)
    worker.submit(lambda: None)
    deadline = time.monotonic() + 5.0
    while worker._error is None and time.monotonic() < deadline:
        time.sleep(0.001)
    with pytest.raises(RuntimeError, match='guard condition gone'):
        worker.wait()
    seen = []
    worker.submit(seen.append, 1)
    while not seen and time.monotonic() < deadline:
        time.sleep(0.001)
    assert seen == [1], 'the thread still runs jobs'
    worker.close()


def test_a_jobs_exception_is_raised_by_the_next_wait_and_the_worker_goes_on():
    worker = Worker('test', 0)

    def bad():
        raise ValueError('refused')

    worker.submit(bad)
    with pytest.raises(ValueError, match='refused'):
        worker.wait()
    worker.wait()  # raised once
    worker.submit(bad)
    with pytest.raises(ValueError, match='refused'):
        worker.submit(lambda: None)  # the next submit raises it, and does not submit
    seen = []
    worker.submit(seen.append, 1)
    worker.wait()
    assert seen == [1]
    worker.submit(bad)
    error = worker.close()
    assert isinstance(error, ValueError), 'close returns what the last job raised'
    with pytest.raises(RuntimeError, match='closed'):
        worker.submit(seen.append, 2)


@pytest.mark.skipif(not LINUX, reason='threads have their own niceness on Linux only')
@pytest.mark.parametrize('niceness', [0, 5, 10, 30])
def test_the_worker_thread_runs_at_the_requested_niceness(niceness):
    base = niceness_here()
    worker = Worker('test', niceness)
    seen = []
    worker.submit(lambda: seen.append(niceness_here()))
    worker.wait()
    worker.close()
    assert seen == [min(19, base + niceness)] and worker.niceness == seen[0]
    assert niceness_here() == base, "the caller's priority is left alone"


@pytest.mark.skipif(not LINUX, reason='threads have their own niceness on Linux only')
def test_lower_priority_changes_the_calling_thread_only():
    base, seen = niceness_here(), []
    thread = threading.Thread(target=lambda: seen.append((lower_priority(3), niceness_here())))
    thread.start()
    thread.join()
    assert seen == [(min(19, base + 3), min(19, base + 3))]
    assert niceness_here() == base
