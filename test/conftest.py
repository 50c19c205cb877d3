"""Shared test set-up: DDS on loopback with a test-only domain, and node executables."""

import contextlib
import importlib.util
import os
import shutil
import signal
import subprocess
import sys

import pytest

# Every test keeps DDS traffic on this machine, in a domain of its own.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ['ROS_DOMAIN_ID'] = os.environ.get('VISUOMOTOR_TEST_DOMAIN_ID',
                                             str(50 + os.getpid() % 50))


def node_executable(name):
    """Return the path of the console script ``name`` as ``ros2 run visuomotor_ros`` finds it.

    Looks in ``<prefix>/lib/visuomotor_ros`` (colcon and the editable install of
    ``make``), then ``<prefix>/bin`` (a plain pip install), then PATH.
    """
    for folder in (os.path.join(sys.prefix, 'lib', 'visuomotor_ros'),
                   os.path.join(sys.prefix, 'bin')):
        path = os.path.join(folder, name)
        if os.access(path, os.X_OK):
            return path
    path = shutil.which(name)
    if path is None:
        pytest.fail('console script %r is not installed; run `make test`' % name)
    return path


@pytest.fixture
def ros_env():
    """Return an environment for node subprocesses: loopback DDS, the test's domain."""
    env = dict(os.environ)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def load_script(path, name):
    """Return the Python file ``path`` (a script of the repository) imported as module ``name``."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_log(log):
    """Return everything written so far to an open log file."""
    log.flush()
    log.seek(0)
    return log.read()


@contextlib.contextmanager
def running_node(executable, args, env, log_path, name=None):
    """Run a node's console script as a process; on exit SIGINT it and assert exit code 0.

    Also asserts the process is still alive when the block ends (it did not die).
    """
    name = name or executable
    log = open(log_path, 'w+')
    process = subprocess.Popen([node_executable(executable)] + list(args), env=env, stdout=log,
                               stderr=subprocess.STDOUT)
    try:
        yield process
        assert process.poll() is None, '%s died:\n%s' % (name, read_log(log))
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            code = process.wait(timeout=30.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            code = 'killed after SIGINT timed out'
        output = read_log(log)
        log.close()
    assert code == 0, '%s exit code %s:\n%s' % (name, code, output)


def _parameters(overrides):
    from rclpy.parameter import Parameter
    return [Parameter(k, value=v) for k, v in overrides.items()]


def node_of(node_class, **overrides):
    """Build ``node_class`` in a context of its own, with parameter overrides: (context, node).

    For in-process tests that call a node's callbacks directly.
    """
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    node = node_class(context=context, parameter_overrides=_parameters(overrides))
    return context, node


def refusal_at_start(node_class, overrides, error=ValueError):
    """Assert ``node_class`` with ``overrides`` raises ``error`` in its constructor; return it.

    (As a process the node then exits with code 2: ``common.run``.)
    """
    import rclpy
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        with pytest.raises(error) as caught:
            node_class(context=context, parameter_overrides=_parameters(overrides))
        return caught.value
    finally:
        rclpy.shutdown(context=context)


def pytest_terminal_summary(terminalreporter):
    """Say how many launch_testing tests were skipped, and what covers their ground here."""
    skipped = [report for report in terminalreporter.stats.get('skipped', [])
               if 'launch_testing' in str(report.longrepr)]
    if skipped:
        terminalreporter.write_line(
            '%d launch_testing test module(s) skipped: launch_testing is not installed (run '
            '`colcon test` on a ROS 2 Jazzy install); the process-level tests test_graph.py, '
            'test_launch_params.py, test_soak.py and test_environment.py cover their ground '
            'here' % len(skipped))
