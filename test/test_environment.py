"""Nodes leave DDS discovery to the deployment: they never set the discovery variables.

``ROS_AUTOMATIC_DISCOVERY_RANGE`` and ``ROS_DOMAIN_ID`` are the deployment's
choice (a robot whose nodes run on two machines needs the subnet); the tests
(conftest), the Makefile, the demo and the scripts keep DDS on loopback, and
only when the variable is not set already.
"""

import json
import os
import signal
import subprocess
import sys

import pytest

from conftest import read_log
from visuomotor_ros import graph_demo
from visuomotor_ros.launch_params import (BLAS_THREAD_VARIABLES, launched_environment,
                                          node_environment, OPENCV_THREAD_VARIABLE,
                                          thread_environment)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VARIABLES = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')

#: Runs the servo node's real ``main()`` in this process; prints the variables at exit.
WRAPPER = '''
import atexit, json, os, sys
names = %r
before = {k: os.environ.get(k) for k in names}
atexit.register(lambda: print('ENV ' + json.dumps({'before': before, 'after': {
    k: os.environ.get(k) for k in names}}), flush=True))
sys.argv = ['servo', '--ros-args', '-p', 'mode:=idle']
from visuomotor_ros.nodes.servo import main
main()
''' % (VARIABLES,)


def test_no_node_module_touches_the_environment():
    folder = os.path.join(ROOT, 'visuomotor_ros', 'nodes')
    for name in sorted(os.listdir(folder)):
        if name.endswith('.py'):
            text = open(os.path.join(folder, name)).read()
            for call in ('os.environ', 'putenv'):
                assert call not in text, '%s touches the environment (%s)' % (name, call)


@pytest.mark.parametrize('given', [None, 'OFF', 'LOCALHOST'])
def test_a_node_process_keeps_the_discovery_range_it_was_given(given, ros_env, tmp_path):
    env = dict(ros_env)
    env.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
    if given is None:
        env['ROS_LOCALHOST_ONLY'] = '1'   # unset range: the older variable keeps DDS local
    else:
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = given
    log = open(tmp_path / 'servo.log', 'w+')
    process = subprocess.Popen([sys.executable, '-c', WRAPPER], env=env, stdout=log,
                               stderr=subprocess.STDOUT)
    try:
        deadline = 60.0
        while 'servo ready' not in read_log(log) and deadline > 0 and process.poll() is None:
            try:
                process.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                deadline -= 0.1
        assert 'servo ready' in read_log(log), read_log(log)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        code = process.wait(timeout=30.0)
    output = read_log(log)
    assert code == 0, output
    line, = [x for x in output.splitlines() if x.startswith('ENV ')]
    seen = json.loads(line[4:])
    assert seen['before']['ROS_AUTOMATIC_DISCOVERY_RANGE'] == given
    assert seen['after'] == seen['before'], seen
    assert seen['after']['ROS_DOMAIN_ID'] == env['ROS_DOMAIN_ID']


def test_the_demo_sets_loopback_only_when_unset():
    assert graph_demo.discovery_env({})['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    given = graph_demo.discovery_env({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'})
    assert given['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'


@pytest.mark.parametrize('script', ['bench_bridge.py', 'bench_latency.py', 'soak.py'])
def test_the_scripts_set_loopback_and_their_domain_only_when_unset(script):
    text = open(os.path.join(ROOT, 'scripts', script)).read()
    for variable in VARIABLES:
        assert "os.environ.setdefault('%s'" % variable in text, (script, variable)
        assert "os.environ['%s'] =" % variable not in text


def test_the_makefile_exports_loopback_only_when_unset():
    text = open(os.path.join(ROOT, 'Makefile')).read()
    assert 'export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST' in text


#: Prints how many threads this process runs once numpy (OpenBLAS) and OpenCV have worked.
THREADS = '''
import os, cv2, numpy as np
image = np.zeros((480, 640), np.uint8)
cv2.GaussianBlur(image, (5, 5), 0)
cv2.matchTemplate(image, image[:32, :32], cv2.TM_SQDIFF)
np.linalg.solve(np.eye(300) + 0.1, np.ones(300))
print(len(os.listdir('/proc/self/task')))
'''
ONE = {'OPENBLAS_NUM_THREADS': '1', OPENCV_THREAD_VARIABLE: '1'}


def test_every_node_runs_its_numerics_on_one_thread_unless_the_deployment_chose():
    for node in ('bridge', 'tracker', 'learner', 'servo', 'visualizer'):
        env = node_environment(node, {})
        assert {k: env[k] for k in ONE} == ONE, node
    for name in BLAS_THREAD_VARIABLES:
        assert thread_environment({name: '4'}) == {OPENCV_THREAD_VARIABLE: '1'}, name
        assert thread_environment({name: ''}) == ONE, 'empty: not chosen'
    assert thread_environment({OPENCV_THREAD_VARIABLE: '2'}) == {'OPENBLAS_NUM_THREADS': '1'}


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason='no worker threads on one core')
def test_a_process_started_as_the_launch_files_do_runs_on_one_thread():
    plain = {k: v for k, v in os.environ.items()
             if k not in BLAS_THREAD_VARIABLES + (OPENCV_THREAD_VARIABLE,)}
    counts = {}
    for name, env in (('default', plain),
                      ('as launched', launched_environment('tracker', plain))):
        output = subprocess.run([sys.executable, '-c', THREADS], env=env, check=True,
                                capture_output=True, text=True).stdout
        counts[name] = int(output.split()[-1])
    print('threads once numpy and OpenCV have worked: %s' % counts)
    assert counts['as launched'] == 1, 'a worker thread started anyway'
    assert counts['default'] > 1, 'the libraries start no workers here: the test cannot fail'
