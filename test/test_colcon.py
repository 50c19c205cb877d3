"""Packaging: the launch files compile, and a ``colcon build`` of the package installs every node.

What the launch files give each node (arguments, parameter lists, remappings,
with the real parameter precedence) is tested in ``test_launch_params.py``;
the launch files themselves run under ``launch_testing`` in
``test_launch_sim.py`` (on a ROS install). The colcon build runs on a copy of
the git-tracked files in a temporary folder and never writes into the
repository.
"""

import os
import py_compile
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAUNCH = os.path.join(ROOT, 'launch')
NODES = ('bridge', 'tracker', 'learner', 'servo')


@pytest.mark.parametrize('name', ['sim.launch.py', 'visuomotor.launch.py'])
def test_launch_files_compile(name, tmp_path):
    py_compile.compile(os.path.join(LAUNCH, name), cfile=str(tmp_path / 'out.pyc'),
                       doraise=True)


def git_files():
    out = subprocess.run(['git', 'ls-files', '-z'], cwd=ROOT, check=True,
                         capture_output=True).stdout.decode()
    return [f for f in out.split('\0') if f and os.path.isfile(os.path.join(ROOT, f))]


def test_colcon_build_installs_nodes_launch_and_config(tmp_path):
    """Default (isolated) layout: install/<package>/lib/<package>/<node>, share/<package>/...

    colcon runs ``setup.py`` through setuptools' develop/install commands, so
    setup.cfg's ``install_scripts=$base/lib/visuomotor_ros`` puts the console
    scripts where ``ros2 run`` looks.
    """
    colcon = os.path.join(sys.prefix, 'bin', 'colcon')
    if not os.access(colcon, os.X_OK):
        colcon = shutil.which('colcon')
    assert colcon, 'colcon is not installed in the venv (colcon-common-extensions)'
    source = tmp_path / 'ws' / 'src' / 'visuomotor_ros'
    for name in git_files():
        if name.startswith('results/') or name.startswith('.ci/'):
            continue
        target = source / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(os.path.join(ROOT, name), target)
    for name in ('launch/sim.launch.py', 'launch/visuomotor.launch.py',
                 'config/visuomotor.yaml'):  # also when not committed yet
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(os.path.join(ROOT, name), source / name)
    ws = tmp_path / 'ws'
    env = dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep
               + os.environ.get('PATH', ''))
    result = subprocess.run(
        [colcon, 'build', '--base-paths', 'src', '--build-base', str(ws / 'build'),
         '--install-base', str(ws / 'install'), '--event-handlers', 'console_direct-'],
        cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    prefix = ws / 'install' / 'visuomotor_ros'
    for node in NODES:
        assert os.access(prefix / 'lib' / 'visuomotor_ros' / node, os.X_OK), node
    share = prefix / 'share' / 'visuomotor_ros'
    for name in ('launch/sim.launch.py', 'launch/visuomotor.launch.py',
                 'config/visuomotor.yaml', 'package.xml', 'sim/wam.urdf'):
        assert (share / name).is_file(), name
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'visuomotor_ros').is_file()
