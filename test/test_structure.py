"""The package's shape: no class over 300 lines, no function over 60, the layers in order.

Lines are counted from a ``def``/``class`` line to its last line, docstring
included. Exceptions are listed in :data:`LONGER` with the reason; a listed
exception that has become short enough fails too, so the list stays true.
"""

import ast
import os

PACKAGE = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'visuomotor_ros')
MAX_CLASS, MAX_FUNCTION = 300, 60
#: (module path, qualified name) -> why it is longer.
LONGER = {}
#: Module prefixes of each layer and the layers it must not import.
LAYERS = {
    'visuomotor_ros.core': ('rclpy', 'visuomotor_ros.nodes', 'visuomotor_ros.simulation',
                            'visuomotor_ros.experiments', 'visuomotor_ros.graph_demo'),
    'visuomotor_ros.simulation': ('rclpy', 'visuomotor_ros.nodes',
                                  'visuomotor_ros.experiments'),
}


def modules():
    """Yield (dotted name, path, parsed tree) of every module of the package."""
    root = os.path.dirname(PACKAGE)
    for folder, _, files in os.walk(PACKAGE):
        for name in sorted(files):
            if name.endswith('.py'):
                path = os.path.join(folder, name)
                dotted = os.path.relpath(path, root)[:-3].replace(os.sep, '.')
                with open(path) as stream:
                    yield dotted.replace('.__init__', ''), path, ast.parse(stream.read())


def sizes(tree):
    """Yield (qualified name, kind, lines) of every class and function in ``tree``."""
    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                name = prefix + child.name
                kind = 'class' if isinstance(child, ast.ClassDef) else 'function'
                yield name, kind, child.end_lineno - child.lineno + 1
                yield from walk(child, name + '.')
    yield from walk(tree, '')


def test_no_class_over_300_lines_and_no_function_over_60(capsys):
    too_long, counted, largest = [], 0, {'class': ('', 0), 'function': ('', 0)}
    for dotted, _, tree in modules():
        for name, kind, lines in sizes(tree):
            counted += 1
            limit = MAX_CLASS if kind == 'class' else MAX_FUNCTION
            if (dotted, name) not in LONGER and lines > largest[kind][1]:
                largest[kind] = ('%s.%s' % (dotted, name), lines)
            listed = (dotted, name) in LONGER
            if lines > limit and not listed:
                too_long.append('%s %s.%s: %d lines (limit %d)'
                                % (kind, dotted, name, lines, limit))
            elif listed and lines <= limit:
                too_long.append('%s.%s is listed in LONGER but has %d lines'
                                % (dotted, name, lines))
    with capsys.disabled():
        print('\n%d classes and functions; largest class %s (%d), function %s (%d)'
              % (counted, *largest['class'], *largest['function']))
    assert counted > 500
    assert not too_long, '\n'.join(too_long)


def test_the_layers_import_only_downwards():
    wrong = []
    for dotted, _, tree in modules():
        banned = [b for layer, bans in LAYERS.items() if dotted.startswith(layer) for b in bans]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module]
            else:
                continue
            wrong += ['%s imports %s' % (dotted, n) for n in names
                      if any(n == b or n.startswith(b + '.') for b in banned)]
    assert not wrong, wrong
