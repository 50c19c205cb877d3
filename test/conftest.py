"""Shared test set-up: DDS on loopback with a test-only domain, and node executables."""

import os
import shutil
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
