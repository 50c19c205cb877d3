"""Packaging: the launch files, and a ``colcon build`` of the package installing every node.

``launch`` and ``launch_ros`` are not installable here (no ROS install, no
PyPI wheels), so the launch files are compiled and their
``generate_launch_description()`` is run against tiny stand-in modules that
record what the real ones would be given: the node set, the parameter files
and overrides, and the remappings. The colcon build runs on a copy of the
git-tracked files in a temporary folder and never writes into the repository.
"""

import os
import py_compile
import runpy
import shutil
import subprocess
import sys
import types

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAUNCH = os.path.join(ROOT, 'launch')
NODES = ('bridge', 'tracker', 'learner', 'servo')


class _Recorder:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _LaunchConfiguration:
    def __init__(self, name):
        self.name = name

    def __eq__(self, other):
        return isinstance(other, _LaunchConfiguration) and other.name == self.name


@pytest.fixture
def fake_launch(monkeypatch, tmp_path):
    """Inject stand-ins for launch, launch_ros and the ament index into sys.modules."""
    share = tmp_path / 'share' / 'visuomotor_ros'
    (share / 'config').mkdir(parents=True)
    modules = {name: types.ModuleType(name) for name in (
        'launch', 'launch.actions', 'launch.conditions', 'launch.substitutions', 'launch_ros',
        'launch_ros.actions', 'ament_index_python', 'ament_index_python.packages')}
    modules['launch'].LaunchDescription = lambda entities: list(entities)
    modules['launch.actions'].DeclareLaunchArgument = type('DeclareLaunchArgument',
                                                           (_Recorder,), {})
    modules['launch.substitutions'].LaunchConfiguration = _LaunchConfiguration
    modules['launch.conditions'].IfCondition = type('IfCondition', (_Recorder,), {})
    modules['launch_ros.actions'].Node = type('Node', (_Recorder,), {})
    modules['ament_index_python.packages'].get_package_share_directory = (
        lambda package: str(share) if package == 'visuomotor_ros' else None)
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    return share


def describe(path):
    """Return (launch arguments {name: default}, nodes [kwargs]) of a launch file."""
    entities = runpy.run_path(path)['generate_launch_description']()
    arguments = {e.args[0]: e.kwargs['default_value'] for e in entities
                 if type(e).__name__ == 'DeclareLaunchArgument'}
    nodes = [e.kwargs for e in entities if type(e).__name__ == 'Node']
    return arguments, nodes


@pytest.mark.parametrize('name', ['sim.launch.py', 'visuomotor.launch.py'])
def test_launch_files_compile(name, tmp_path):
    py_compile.compile(os.path.join(LAUNCH, name), cfile=str(tmp_path / 'out.pyc'),
                       doraise=True)


def test_sim_launch_starts_the_four_nodes_on_sim_time(fake_launch):
    arguments, nodes = describe(os.path.join(LAUNCH, 'sim.launch.py'))
    assert arguments['params_file'] == str(fake_launch / 'config' / 'visuomotor.yaml')
    assert arguments['use_sim_time'] == 'true'
    visualizer = nodes.pop()
    assert [n['executable'] for n in nodes] == list(NODES)
    assert visualizer['executable'] == 'visualizer' and arguments['visualizer'] == 'true'
    assert visualizer['condition'].args == (_LaunchConfiguration('visualizer'),)
    assert visualizer['parameters'][1]['ground_truth'] is True
    for node in nodes:
        assert node['package'] == 'visuomotor_ros'
        params_file, overrides = node['parameters']
        assert params_file == _LaunchConfiguration('params_file')
        assert overrides == {'use_sim_time': _LaunchConfiguration('use_sim_time')}


def test_robot_launch_has_no_bridge_and_remappable_topics(fake_launch):
    arguments, nodes = describe(os.path.join(LAUNCH, 'visuomotor.launch.py'))
    assert [n['executable'] for n in nodes] == ['tracker', 'learner', 'servo']
    for name in ('left_image', 'right_image', 'joint_states', 'goal_pose', 'motion_status'):
        assert name in arguments
    for node in nodes:
        remapped = dict(node['remappings'])
        assert remapped['stereo/left/image_raw'] == _LaunchConfiguration('left_image')
        assert remapped['goal_pose'] == _LaunchConfiguration('goal_pose')
        assert node['parameters'][0] == _LaunchConfiguration('params_file')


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
