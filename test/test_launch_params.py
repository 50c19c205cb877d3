"""Launch arguments reach their nodes, under the parameter precedence of rcl and rclpy.

``launch``/``launch_ros`` are not installable here, so the launch files are
thin: their arguments, nodes and parameter lists come from
``visuomotor_ros.launch_params`` (``LAUNCH_FILES``, ``node_launch``), the
functions their ``OpaqueFunction`` calls at launch time. For every launch
argument the tests compute what each node receives from those lists, with an
emulation of launch_ros + rcl + rclpy (``launch_params.resolve``) that is
itself checked against the real rcl YAML parser and rclpy (installed here):
a node built in-process with the same ``--params-file`` / ``-p`` arguments.
"""

import ast
import itertools
import os

import numpy as np
import pytest
import rclpy
from rclpy.node import Node
import yaml

from visuomotor_ros import launch_params as lp
from visuomotor_ros.nodes.bridge import BridgeParams
from visuomotor_ros.nodes.learner import LearnerParams
from visuomotor_ros.nodes.servo import ServoParams
from visuomotor_ros.nodes.tracker import TrackerParams

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, 'config', 'visuomotor.yaml')
SPECS = {'bridge': BridgeParams, 'tracker': TrackerParams, 'learner': LearnerParams,
         'servo': ServoParams}


def received_by_rclpy(arguments, name, namespace=None):
    """Return ``{parameter: value}`` a real rclpy node ``name`` gets from ROS ``arguments``.

    The node's parameter overrides as rclpy resolves them from the command line
    (what ``declare_parameter`` then takes instead of a default).
    """
    context = rclpy.Context()
    rclpy.init(args=['--ros-args'] + list(arguments), context=context)
    try:
        node = Node(name, namespace=namespace, context=context)
        values = {k: p.value for k, p in node._parameter_overrides.items()}
        node.destroy_node()
        return values
    finally:
        rclpy.shutdown(context=context)


def ros_arguments(sources, tmp_path):
    """Return the ``--params-file`` / ``-p`` arguments of :class:`launch_params.Source` s."""
    arguments = []
    for k, source in enumerate(sources):
        if source.kind == 'file':
            path = tmp_path / ('source_%d.yaml' % k)
            path.write_text(source.value)
            arguments += ['--params-file', str(path)]
        else:
            node, parameter, value = source.value
            arguments += ['-p', '%s%s:=%s' % (node + ':' if node else '', parameter,
                                              yaml.safe_dump(value).splitlines()[0])]
    return arguments


def comparable(values):
    return {k: list(v) if isinstance(v, (list, tuple, np.ndarray)) else v
            for k, v in values.items()}


def file_source(sections):
    """Return a file source of ``[(section, {parameter: value})]``, in that order."""
    text = ''.join(yaml.safe_dump({key: {'ros__parameters': values}}) for key, values
                   in sections)
    return lp.Source('file', text)


#: Situations of precedence: (sources, node, namespace). Values are distinct per entry.
SITUATIONS = [
    # The bug of issue 14: a dict after the file lands in /** and loses to /**/servo.
    ([file_source([('/**', {'a': 1}), ('/**/servo', {'a': 2})]),
      file_source([('/**', {'a': 3})])], 'servo', None),
    # The fix: the override under the node's sections wins.
    ([file_source([('/**', {'a': 1}), ('/**/servo', {'a': 2})]),
      file_source([('/**/servo', {'a': 3}), ('/**', {'a': 4})])], 'servo', None),
    # Exact name before / after the wildcard section in one file: the later one wins.
    ([file_source([('/servo', {'a': 1}), ('/**/servo', {'a': 2})])], 'servo', None),
    ([file_source([('/**/servo', {'a': 1}), ('/servo', {'a': 2})])], 'servo', None),
    # A second file reopening the first section: merged into its first position.
    ([file_source([('/servo', {'a': 1}), ('/**/servo', {'a': 2})]),
      file_source([('/servo', {'a': 3})])], 'servo', None),
    # -p rules: global (/**) loses to a file's node section; node-specific wins.
    ([file_source([('/**', {'a': 1}), ('/**/servo', {'a': 2})]),
      lp.Source('rule', ('', 'a', 5))], 'servo', None),
    ([file_source([('/**', {'a': 1}), ('/**/servo', {'a': 2})]),
      lp.Source('rule', ('servo', 'a', 5))], 'servo', None),
    # Namespaces: /** any depth, /* one level, other nodes untouched.
    ([file_source([('/**', {'a': 1, 'b': 1}), ('/*/servo', {'a': 2}),
                   ('/robot/servo', {'b': 3}), ('/**/learner', {'a': 9})])], 'servo', 'robot'),
    ([file_source([('/**', {'a': 1}), ('/*/servo', {'a': 2}), ('/**/learner', {'a': 9})])],
     'servo', None),
    # Nested keys: /** then servo inside is /**/servo; nested parameter names are dotted.
    ([lp.Source('file', yaml.safe_dump({'/**': {'servo': {'ros__parameters': {
        'a': 7, 'qos': {'depth': 3}}}, 'ros__parameters': {'a': 6}}}, sort_keys=False))],
     'servo', None),
]


@pytest.mark.parametrize('sources, name, namespace', SITUATIONS)
def test_the_emulation_agrees_with_rcl_and_rclpy(sources, name, namespace, tmp_path):
    fqn = '/' + name if namespace is None else '/%s/%s' % (namespace, name)
    emulated = lp.resolve(sources, fqn)
    real = received_by_rclpy(ros_arguments(sources, tmp_path), name, namespace)
    assert comparable(real) == comparable(emulated)


def test_the_emulation_agrees_with_rclpy_on_random_orders(tmp_path):
    # Seeded: every order of four sections over two files, values distinct.
    rng = np.random.default_rng(14)
    keys = ['/**', '/**/servo', '/servo', '/*']
    checked = 0
    for order in itertools.permutations(keys):
        split = int(rng.integers(1, 4))
        sources = [file_source([(k, {'a': 10 * j + 1, 'b': j}) for j, k in
                                enumerate(order[:split])]),
                   file_source([(k, {'a': 10 * j + 2}) for j, k in enumerate(order[split:])])]
        real = received_by_rclpy(ros_arguments(sources, tmp_path), 'servo')
        assert real == lp.resolve(sources, '/servo'), order
        checked += 1
    print('\n%d orders of %s in two files: the emulation agrees with rclpy' % (checked, keys))
    assert checked == 24


def test_launch_ros_dicts_go_to_the_global_section_unless_a_namespace_is_given():
    dict_source, = lp.sources_from_launch([{'x': 1}], '/servo')
    assert lp.parse_parameter_yaml(dict_source.value) == [('/**', {'x': 1})]
    named, = lp.sources_from_launch([{'x': 1}], '/robot/servo', namespace_given=True)
    assert lp.parse_parameter_yaml(named.value) == [('/robot/servo', {'x': 1})]
    rule, = lp.sources_from_launch([('x', 2)], '/servo')
    assert rule == lp.Source('rule', ('', 'x', 2))


def test_the_old_launch_form_lost_the_features_frame_argument():
    # Main's visuomotor.launch.py: parameters=[params_file, {'features_frame': ...}].
    sources = lp.sources_from_launch([CONFIG, {'features_frame': 'my_cam_optical'}], '/servo')
    assert lp.resolve(sources, '/servo')['features_frame'] == 'left_camera_optical'


def non_default(argument):
    """Return a launch argument value different from its default (and the YAML's)."""
    if argument.kind is bool:
        return 'false' if argument.default == 'true' else 'true'
    if argument.remaps:
        return '/robot/' + argument.name
    return 'my_cam_optical'


def launched(launch_file, values, tmp_path):
    """Return node_launch's lists, the override files written under ``tmp_path``."""
    def write(node, text):
        path = tmp_path / ('%s_overrides.yaml' % node)
        path.write_text(text)
        return str(path)
    return lp.node_launch(launch_file, values, write=write)


def defaults(launch_file, params_file=CONFIG):
    _, arguments = lp.LAUNCH_FILES[launch_file]
    return {a.name: params_file if a.default is None else a.default for a in arguments}


CASES = [(f, a) for f, (_, arguments) in sorted(lp.LAUNCH_FILES.items()) for a in arguments
         if a.name != 'params_file']


@pytest.mark.parametrize('launch_file, argument', CASES,
                         ids=['%s:%s' % (f, a.name) for f, a in CASES])
def test_every_launch_argument_reaches_its_nodes(launch_file, argument, tmp_path):
    values = dict(defaults(launch_file), **{argument.name: non_default(argument)})
    expected = lp.typed(argument, values[argument.name])
    nodes, _ = lp.LAUNCH_FILES[launch_file]
    entries = launched(launch_file, values, tmp_path)
    assert [name for name, _, _ in entries] == list(nodes)
    for name, parameters, remappings in entries:
        assert parameters[0] == CONFIG, 'the params file comes first'
        if argument.remaps:
            assert (argument.remaps, expected) in remappings
            continue
        if name not in argument.nodes:
            continue
        # What the node declares (the argument names a real parameter of the right type).
        # (use_sim_time is rclpy's own, a bool).
        spec = SPECS[name].__dataclass_fields__.get(argument.parameter)
        default = False if argument.parameter == 'use_sim_time' else spec.default
        assert isinstance(expected, type(default)), (argument, default)
        emulated = lp.resolve(lp.sources_from_launch(parameters, '/' + name), '/' + name)
        assert emulated[argument.parameter] == expected, (name, emulated)
        real = received_by_rclpy(ros_arguments(lp.sources_from_launch(parameters, '/' + name),
                                               tmp_path), name)
        assert real[argument.parameter] == expected, (name, real)


def test_features_frame_reaches_the_servo_of_the_robot_launch(tmp_path):
    values = dict(defaults('visuomotor.launch.py'), features_frame='my_cam_optical')
    entries = {name: parameters for name, parameters, _ in
               launched('visuomotor.launch.py', values, tmp_path)}
    sources = lp.sources_from_launch(entries['servo'], '/servo')
    assert received_by_rclpy(ros_arguments(sources, tmp_path), 'servo')[
        'features_frame'] == 'my_cam_optical'
    # Everything else of the params file still arrives.
    assert lp.resolve(sources, '/servo')['tolerance'] == 1.0


def test_a_params_file_argument_is_the_file_every_node_reads(tmp_path):
    custom = tmp_path / 'mine.yaml'
    custom.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'use_sim_time': True}},
                                      '/servo': {'ros__parameters': {'tolerance': 0.25}},
                                      '/**/tracker': {'ros__parameters': {'use_sim_time':
                                                                          False}}}))
    for launch_file in lp.LAUNCH_FILES:
        values = defaults(launch_file, str(custom))
        for name, parameters, _ in launched(launch_file, values, tmp_path):
            assert parameters[0] == str(custom)
            got = lp.resolve(lp.sources_from_launch(parameters, '/' + name), '/' + name)
            # use_sim_time is a launch argument: it wins over every section of the file.
            expected_time = values['use_sim_time'] == 'true'
            assert got['use_sim_time'] is expected_time, (launch_file, name, got)
            if name == 'servo':
                assert got['tolerance'] == 0.25


def test_bad_launch_argument_values_are_refused():
    argument = lp.LAUNCH_FILES['sim.launch.py'][1][1]
    assert lp.typed(argument, 'True') is True
    with pytest.raises(ValueError, match='true or false'):
        lp.typed(argument, 'yes')
    with pytest.raises(ValueError, match='mapping'):
        lp.parse_parameter_yaml('- 1\n- 2\n')


@pytest.mark.parametrize('launch_file', sorted(lp.LAUNCH_FILES))
def test_the_launch_files_build_their_description_from_launch_params(launch_file):
    # The launch file's generator is launch_params.launch_description(<its own name>):
    # the arguments it declares and the parameter lists of its nodes are those tested here.
    path = os.path.join(ROOT, 'launch', launch_file)
    tree = ast.parse(open(path).read())
    generator, = [f for f in tree.body if isinstance(f, ast.FunctionDef)
                  and f.name == 'generate_launch_description']
    call = generator.body[-1].value
    assert isinstance(call, ast.Call) and call.func.id == 'launch_description'
    assert [a.value for a in call.args] == [launch_file]
    imports = [(n.module, [a.name for a in n.names]) for n in tree.body
               if isinstance(n, ast.ImportFrom)]
    assert ('visuomotor_ros.launch_params', ['launch_description']) in imports
