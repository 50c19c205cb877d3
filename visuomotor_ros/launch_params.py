"""What the launch files give each node, and the parameter values a node then receives.

The launch files (``launch/*.launch.py``) are thin: their arguments, nodes and
the parameter list of each node come from :data:`LAUNCH_FILES` and
:func:`node_launch` here, so that the project's tests can check, without
``launch``/``launch_ros`` installed, that every launch argument reaches the
node it is meant for.

How a ROS 2 Jazzy node gets its parameters (launch_ros ``Node`` and rcl):

- ``parameters=[...]``: each entry becomes a command-line source, in order: a
  path is passed as ``--params-file``; a dict is written to a temporary file
  whose only section is ``/**:`` (the node's full name only when the launch
  file gives a namespace too) and passed as ``--params-file``; a
  ``launch_ros.parameter_descriptions.Parameter`` becomes ``-p name:=value``.
- rcl parses every ``--params-file`` and ``-p`` rule, in command-line order, into
  one table of sections keyed by node name as written (``/**``,
  ``/**/servo``, ``/servo``; ``-p`` rules go to ``/**``, ``-p servo:x:=1`` to
  ``servo``). A section name seen again *merges into the existing section*,
  which keeps its first position; within a section a later value wins.
- rclpy then applies the sections whose name matches the node's full name
  (``/*`` one namespace level, ``/**`` any number) *in the table's order*.

So a dict override given after the params file lands in ``/**``, which the
params file already opened first, and loses against the file's later
``/**/servo`` section: the bug of issue 14. :func:`override_sections` instead
repeats each override under every section of the params file that matches
the node, plus ``/**/<name>``: each of those sections then ends with the
override's value, whatever their order.
"""

from dataclasses import dataclass
import os
import re
import tempfile

import yaml


def _sections(document, prefix=''):
    """Yield (node name, {parameter: value}) of an rcl parameter YAML document, in order."""
    if not isinstance(document, dict):
        raise ValueError('a parameter file holds a mapping of node names, got %r'
                         % type(document).__name__)
    for key, value in document.items():
        if key == 'ros__parameters':
            if not isinstance(value, dict):
                raise ValueError('ros__parameters of %r must be a mapping' % prefix)
            yield prefix, dict(_flatten(value))
        else:
            key = str(key)
            yield from _sections(value, prefix.rstrip('/') + '/' + key.lstrip('/')
                                 if prefix else key)


def _flatten(parameters, prefix=''):
    """Yield (dotted name, value): nested mappings are parameter namespaces."""
    for key, value in parameters.items():
        name = prefix + str(key)
        if isinstance(value, dict):
            yield from _flatten(value, name + '.')
        else:
            yield name, value


def parse_parameter_yaml(text):
    """Return the sections of an rcl parameter file: [(node name, {name: value})], in order.

    Node names are the nested keys above ``ros__parameters`` joined by '/',
    as rcl's YAML parser keys them (``/**:`` with ``servo:`` inside is
    ``/**/servo``); parameter names join nested keys below it by '.'.
    """
    return list(_sections(yaml.safe_load(text) or {}))


def node_matches(section, fqn):
    """Return whether the section ``section`` applies to the node ``fqn`` (rclpy's rule).

    ``/*`` matches one namespace level, ``/**`` any number (``/**/servo``
    matches ``/servo`` and ``/robot/servo``); a name without a leading '/'
    is taken from the root.
    """
    name = section if section.startswith('/') else '/' + section
    pattern = name.replace('/*', r'(/\w+)')
    return re.fullmatch(pattern, fqn) is not None


@dataclass(frozen=True)
class Source:
    """One command-line parameter source of a node, as launch_ros passes it.

    Attributes
    ----------
    kind : str
        'file' (``--params-file``, ``value`` its YAML text) or 'rule' (``-p``,
        ``value`` a ``(node name or '', parameter, value)`` triple).
    value : object
    """

    kind: str
    value: object


def sources_from_launch(parameters, fqn, namespace_given=False, read=None):
    """Return the :class:`Source` list launch_ros makes of a ``Node(parameters=...)`` list.

    Parameters
    ----------
    parameters : list
        Entries as a launch file gives them, substitutions performed: a path
        (str or ``os.PathLike``), a dict, or a ``(name, value)`` pair standing
        for a ``launch_ros`` ``Parameter``.
    fqn : str
        The node's full name, e.g. ``'/servo'``.
    namespace_given : bool
        Whether the launch file gives the node a namespace: only then does
        launch_ros write a dict under the node's name instead of ``/**``.
    read : callable, optional
        Returns a file's text (default: open and read).
    """
    read = read or _read
    sources = []
    for entry in parameters:
        if isinstance(entry, dict):
            key = fqn if namespace_given else '/**'
            sources.append(Source('file', yaml.safe_dump({key: {'ros__parameters': entry}})))
        elif isinstance(entry, tuple):
            sources.append(Source('rule', ('',) + tuple(entry)))
        else:
            sources.append(Source('file', read(os.fspath(entry))))
    return sources


def _read(path):
    with open(path) as stream:
        return stream.read()


def resolve(sources, fqn):
    """Return the parameters ``{name: value}`` the node ``fqn`` receives from ``sources``.

    Emulates rcl and rclpy (see the module docstring): one table of sections
    filled in source order, a repeated section merged into its first
    position, later values winning within a section; then the sections
    matching ``fqn`` applied in table order.

    Parameters
    ----------
    sources : list of Source
    fqn : str
    """
    table = {}
    for source in sources:
        if source.kind == 'file':
            entries = parse_parameter_yaml(source.value)
        elif source.kind == 'rule':
            node, name, value = source.value
            entries = [(node or '/**', {name: value})]
        else:
            raise ValueError('unknown parameter source %r' % (source.kind,))
        for section, values in entries:
            table.setdefault(section, {}).update(values)
    received = {}
    for section, values in table.items():
        if node_matches(section, fqn):
            received.update(values)
    return received


def override_sections(params_text, name, overrides, fqn=None):
    """Return a parameter file's text giving ``overrides`` to node ``name`` over ``params_text``.

    The overrides go under ``/**/<name>`` and under every other section of
    ``params_text`` that matches the node (``fqn``, default ``'/' + name``),
    so that, passed after the params file, each of its values wins
    (:func:`resolve`).
    """
    fqn = fqn or '/' + name
    keys = ['/**/%s' % name] + [section for section, _ in parse_parameter_yaml(params_text)
                                if node_matches(section, fqn)]
    document = {}
    for key in dict.fromkeys(keys):
        document[key] = {'ros__parameters': dict(overrides)}
    return yaml.safe_dump(document, default_flow_style=None, sort_keys=False)


@dataclass(frozen=True)
class Argument:
    """A launch argument.

    Attributes
    ----------
    name : str
    default : str
        As ``DeclareLaunchArgument(default_value=...)``; ``None``: the installed
        ``config/visuomotor.yaml`` (``params_file``).
    description : str
    parameter : str
        The node parameter it sets ('' if none).
    nodes : tuple of str
        The nodes whose ``parameter`` it sets.
    kind : type
        The parameter's type (the launch argument is a string).
    remaps : str
        The topic it remaps in every node ('' if none).
    starts : tuple of str
        The nodes it starts (a bool argument: 'false' leaves them out).
    """

    name: str
    default: object
    description: str
    parameter: str = ''
    nodes: tuple = ()
    kind: type = str
    remaps: str = ''
    starts: tuple = ()


PARAMS_FILE = Argument('params_file', None, 'parameter file of all nodes')
SIM_NODES = ('bridge', 'tracker', 'learner', 'servo')
#: The simulation's nodes with the visualizer (overlay and markers), which the launch
#: argument ``visualizer`` leaves out.
SIM_GRAPH = SIM_NODES + ('visualizer',)
ROBOT_NODES = ('tracker', 'learner', 'servo')

#: Launch file -> (nodes, arguments).
LAUNCH_FILES = {
    'sim.launch.py': (SIM_GRAPH, (
        PARAMS_FILE,
        Argument('use_sim_time', 'true', 'run on the bridge clock (/clock)', 'use_sim_time',
                 SIM_GRAPH, bool),
        Argument('visualizer', 'true', 'start the visualizer (visuomotor/overlay, '
                 'visuomotor/markers); it costs nothing while nobody watches', kind=bool,
                 starts=('visualizer',)),
    )),
    'visuomotor.launch.py': (ROBOT_NODES, (
        PARAMS_FILE,
        Argument('use_sim_time', 'false', 'true when the robot publishes /clock',
                 'use_sim_time', ROBOT_NODES, bool),
        Argument('features_frame', '', "frame id of the left images (the features' frame) "
                 "the servo accepts; '' accepts any", 'features_frame', ('servo',)),
    ) + tuple(Argument(name, topic, 'topic of ' + name, remaps=topic)
              for name, topic in (('left_image', 'stereo/left/image_raw'),
                                  ('right_image', 'stereo/right/image_raw'),
                                  ('joint_states', 'joint_states'),
                                  ('ee_pose', 'ee_pose'),
                                  ('goal_pose', 'goal_pose'),
                                  ('motion_status', 'motion_status')))),
}


def typed(argument, text):
    """Return the launch argument's string ``text`` as its parameter's type."""
    if argument.kind is bool:
        value = text.strip().lower()
        if value not in ('true', 'false'):
            raise ValueError('%s must be true or false, got %r' % (argument.name, text))
        return value == 'true'
    return argument.kind(text)


def started(launch_file, values):
    """Return the nodes of ``launch_file`` that the argument ``values`` start, in order.

    A node named in an argument's ``starts`` is left out when that argument is false.
    """
    nodes, arguments = LAUNCH_FILES[launch_file]
    off = {node for a in arguments if a.starts and not typed(a, values[a.name])
           for node in a.starts}
    return [node for node in nodes if node not in off]


def node_launch(launch_file, values, write=None):
    """Return ``[(node, parameters, remappings)]`` of a launch file for launch argument values.

    Parameters
    ----------
    launch_file : str
        A key of :data:`LAUNCH_FILES`.
    values : mapping
        ``{argument: string}`` as the launch arguments evaluate (every
        argument, ``params_file`` a path).
    write : callable, optional
        ``write(node, text)`` stores an override file and returns its path
        (default: a temporary file, as launch_ros does with dicts).

    Returns
    -------
    list of (str, list, list)
        For each node: its name, its ``parameters`` list (the params file,
        then the file of the launch arguments' overrides) and its
        ``remappings`` ``[(topic, new topic)]``.
    """
    _, arguments = LAUNCH_FILES[launch_file]
    write = write or _write_temporary
    params_file = values['params_file']
    params_text = _read(params_file)
    launched = []
    for node in started(launch_file, values):
        overrides = {a.parameter: typed(a, values[a.name]) for a in arguments
                     if node in a.nodes}
        parameters = [params_file]
        if overrides:
            parameters.append(write(node, override_sections(params_text, node, overrides)))
        remappings = [(a.remaps, values[a.name]) for a in arguments if a.remaps]
        launched.append((node, parameters, remappings))
    return launched


def _write_temporary(node, text):
    with tempfile.NamedTemporaryFile('w', prefix='visuomotor_%s_overrides_' % node,
                                     suffix='.yaml', delete=False) as stream:
        stream.write(text)
        return stream.name


#: The variables naming Fast DDS's default XML profile file (Fast DDS 2, then 3).
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')

#: Node -> its Fast DDS profile below the share directory: the bridge sends 1.8 MB
#: stereo frames, more than the default 512 KB shared-memory segment holds.
PROFILES = {'bridge': ('config', 'fastdds.xml')}


def transport_environment(environ, profile):
    """Return the environment variables to set so that Fast DDS loads ``profile``.

    Empty if ``environ`` names a profile already (the deployment's choice wins)
    or ``profile`` is None; other middlewares than Fast DDS ignore them.

    Parameters
    ----------
    environ : mapping
        The environment the node would start with.
    profile : str or None
        Path of the XML profile (``config/fastdds.xml``).
    """
    if profile is None or any(environ.get(name) for name in PROFILE_VARIABLES):
        return {}
    return {name: profile for name in PROFILE_VARIABLES}


#: The variables OpenBLAS (numpy's BLAS) takes its thread count from, in its order.
BLAS_THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'GOTO_NUM_THREADS', 'OMP_NUM_THREADS')
#: The variable OpenCV's ``parallel_for`` takes its thread count from (the tracker's kernels).
OPENCV_THREAD_VARIABLE = 'OPENCV_FOR_THREADS_NUM'


def thread_environment(environ):
    """Return the variables that run a node's BLAS and OpenCV on its own thread.

    A node is one executor thread; OpenBLAS and OpenCV would each start a
    worker per core, and their workers spin while they wait for work. On a
    robot's computer shared by the graph's nodes those spinning workers take
    the cores the other nodes need (``scripts/bench_latency.py`` and the soak
    measure the graph with them); a node runs its numerics on its own thread
    instead. A deployment that sets any of :data:`BLAS_THREAD_VARIABLES`
    (or :data:`OPENCV_THREAD_VARIABLE`) keeps its choice for that library.
    """
    env = {}
    if not any(environ.get(name) for name in BLAS_THREAD_VARIABLES):
        env['OPENBLAS_NUM_THREADS'] = '1'
    if not environ.get(OPENCV_THREAD_VARIABLE):
        env[OPENCV_THREAD_VARIABLE] = '1'
    return env


def node_environment(node, environ, share=None):
    """Return the variables to add to ``environ`` when node ``node`` starts.

    Every node's numerics threads (:func:`thread_environment`) and the node's
    transport profile (:data:`PROFILES`). The nodes never touch their
    environment: the launch files (``additional_env``), the repo's graph
    (``graph_demo.Graph``) and the scripts that start nodes add these.
    ``share`` is the package's share directory (default: the installed one).
    """
    env = thread_environment(environ)
    if node not in PROFILES:
        return env
    if share is None:
        from visuomotor_ros.paths import share_directory
        share = share_directory()
    path = os.path.join(share, *PROFILES[node])
    return dict(env, **transport_environment(environ, path if os.path.exists(path) else None))


def launched_environment(node, environ, share=None):
    """Return the whole environment node ``node`` starts with: ``environ`` and its additions.

    What the launch files give a node (:func:`node_environment` added to the
    launching shell's ``environ``), for the repo's graph and scripts that
    start node processes themselves.
    """
    return dict(environ, **node_environment(node, environ, share))


def launch_description(launch_file):
    """Return the ``LaunchDescription`` of ``launch_file`` (needs ``launch`` and ``launch_ros``).

    Declares every argument of :data:`LAUNCH_FILES` (``params_file`` defaults
    to the installed ``config/visuomotor.yaml``) and, once they are evaluated,
    starts the nodes with :func:`node_launch`'s parameters and remappings.
    """
    from ament_index_python.packages import get_package_share_directory
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    _, arguments = LAUNCH_FILES[launch_file]
    share = get_package_share_directory('visuomotor_ros')
    default_params = os.path.join(share, 'config', 'visuomotor.yaml')

    def launch_nodes(context):
        values = {a.name: LaunchConfiguration(a.name).perform(context) for a in arguments}
        return [Node(package='visuomotor_ros', executable=name, name=name, output='screen',
                     parameters=parameters, remappings=remappings,
                     additional_env=node_environment(name, os.environ, share) or None)
                for name, parameters, remappings in node_launch(launch_file, values)]

    return LaunchDescription([
        DeclareLaunchArgument(a.name, description=a.description,
                              default_value=default_params if a.default is None else a.default)
        for a in arguments] + [OpaqueFunction(function=launch_nodes)])
