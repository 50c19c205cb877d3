"""Render the generated blocks of README.md and docs/*.md from their sources.

Every reference table and every measured figure in the docs sits between two
markers and is written by this module, never by hand::

    <!-- BEGIN GENERATED: parameters visuomotor_ros.nodes.servo.ServoParams -->
    ...
    <!-- END GENERATED: parameters visuomotor_ros.nodes.servo.ServoParams -->

Kinds of block (the words after ``GENERATED:``):

``parameters <module>.<Class>``
    A node's parameter table from its frozen parameter dataclass: each field's
    ``ParameterDescriptor`` (the one the node declares, so what
    ``ros2 param describe`` shows) gives the description, range, constraints
    and read-only flag; the field's default gives type and default. Under the
    table, what the spec's checks of combinations require (its ``combinations``).
``config <module>.<Class>``
    A configuration dataclass (e.g. ``LearnerConfig``): type and description
    from the numpydoc ``Attributes`` section of its docstring, defaults from
    the fields.
``table <name>``
    A results table: the table spec ``<name>`` of ``docs/tables.yaml`` maps
    JSON paths of a committed ``results/*.json`` to cells (see
    :func:`render_table`); the command that writes the JSON is printed under it.

A key, file or docstring entry that is missing fails loudly with its name
(:class:`DocsError`), unless a table cell names the text of an absent key
(``if_missing``, e.g. an arm not run in one world); nothing is ever rendered
blank.

Usage::

    python -m visuomotor_ros.docs           # rewrite the blocks in place
    python -m visuomotor_ros.docs --check   # exit 1 and name the stale blocks
"""

import argparse
from dataclasses import fields, is_dataclass, MISSING
import importlib
import inspect
import json
import os
import re
import sys

import yaml

#: The files whose generated blocks are rendered, relative to the repository root.
DOC_FILES = ('README.md', 'docs/*.md')
#: Keys of a cell spec (see :func:`render_cell`); a row may carry them for all its cells.
CELL_KEYS = ('text', 'path', 'paths', 'template', 'format', 'formats', 'scale', 'if_null',
             'if_missing', 'join', 'source', 'if_true', 'if_false', 'at_most', 'at_least',
             'thousands')
#: Keys of a table spec, of a column and of a row (besides the cell-spec keys).
TABLE_KEYS = ('source', 'command', 'row_header', 'columns', 'rows', 'note')
COLUMN_KEYS = ('header',)
ROW_KEYS = ('label', 'key', 'cells')
#: Stands for a value whose key is absent (a cell with ``if_missing``).
ABSENT = object()
#: The table specs, relative to the repository root.
TABLE_SPECS = 'docs/tables.yaml'

BLOCK = re.compile(r'(?P<begin><!-- BEGIN GENERATED: (?P<name>[^>]+?) -->\n)(?P<body>.*?)'
                   r'(?P<end><!-- END GENERATED: (?P=name) -->)', re.S)
MARKER = re.compile(r'<!-- (BEGIN|END) GENERATED: ([^>]+?) -->')


class DocsError(ValueError):
    """A generated block cannot be rendered: a missing source, key or description."""


def repository_root():
    """Return the repository root (the folder holding README.md and visuomotor_ros/)."""
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def doc_paths(root):
    """Return the paths (relative to ``root``) of every file with generated blocks."""
    paths = []
    for pattern in DOC_FILES:
        folder, _, name = pattern.rpartition('/')
        if name.startswith('*'):
            directory = os.path.join(root, folder)
            if os.path.isdir(directory):
                paths += sorted(os.path.join(folder, f) for f in os.listdir(directory)
                                if f.endswith(name[1:]))
        elif os.path.exists(os.path.join(root, pattern)):
            paths.append(pattern)
    return paths


# -- cells ------------------------------------------------------------------------------------
def cell_text(value):
    """Return ``value`` fit for a markdown table cell (pipes escaped, no newlines)."""
    return str(value).replace('|', '\\|').replace('\n', ' ')


def format_default(value):
    """Return a parameter's default as the docs show it (code-formatted)."""
    if is_dataclass(value) and not isinstance(value, type):
        try:
            plain = value == type(value)()
        except TypeError:
            plain = False
        return '`%s()`' % type(value).__name__ if plain else '`%r`' % (value,)
    if isinstance(value, str):
        return "`''`" if value == '' else '`%s`' % value
    if isinstance(value, (tuple, list)):
        return '`[%s]`' % ', '.join(_plain(v) for v in value)
    return '`%s`' % _plain(value)


def _plain(value):
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        text = '%.6g' % value
        # a double keeps its point, so that `ros2 param set` users type a double
        return text if any(c in text for c in '.eni') else text + '.0'
    return str(value)


def _load_class(dotted):
    module_name, _, class_name = dotted.rpartition('.')
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise DocsError('cannot import %s: %s' % (module_name, error)) from None
    spec_class = getattr(module, class_name, None)
    if spec_class is None or not is_dataclass(spec_class):
        raise DocsError('%s has no dataclass %s' % (module_name, class_name))
    return module, spec_class


# -- parameter tables -------------------------------------------------------------------------
def parameter_descriptor(item):
    """Return the ``ParameterDescriptor`` a node declares for dataclass field ``item``.

    Every node's spec is made by ``nodes.common.param``; its descriptor is
    ``nodes.common.descriptor`` (what ``ros2 param describe`` shows).
    """
    from visuomotor_ros.nodes import common
    if 'param' not in item.metadata:
        raise DocsError('field %r has no parameter spec (make it with nodes.common.param)'
                        % item.name)
    return common.descriptor(item)


def parameter_type(item):
    """Return the ROS parameter type of a field from its default (and array element type)."""
    default = item.default
    names = {bool: 'bool', int: 'integer', float: 'double', str: 'string'}
    if isinstance(default, tuple):
        element = type(default[0]) if default else item.metadata['param'].element
        return names.get(element, element.__name__) + '[]'
    return names.get(type(default), type(default).__name__)


def parameter_range(descriptor):
    """Return the range and constraints of a descriptor as one cell ('' if none)."""
    parts = []
    for ranges in (descriptor.floating_point_range, descriptor.integer_range):
        for r in ranges:
            parts.append('%s – %s' % (_plain(r.from_value), _plain(r.to_value)))
    if descriptor.additional_constraints:
        parts.append(descriptor.additional_constraints)
    return '; '.join(parts)


def render_parameters(dotted):
    """Return the markdown table of the node parameter dataclass ``dotted``.

    Followed by a line naming what its checks of combinations require, if it has any.
    """
    _, spec_class = _load_class(dotted)
    lines = ['| parameter | type | default | range / choices | live | description |',
             '|---|---|---|---|---|---|']
    for item in fields(spec_class):
        if item.default is MISSING:
            raise DocsError('%s.%s has no default' % (dotted, item.name))
        descriptor = parameter_descriptor(item)
        if not descriptor.description:
            raise DocsError('%s.%s has no description' % (dotted, item.name))
        lines.append('| `%s` | %s | %s | %s | %s | %s |' % (
            item.name, parameter_type(item), cell_text(format_default(item.default)),
            cell_text(parameter_range(descriptor)), '' if descriptor.read_only else 'live',
            cell_text(descriptor.description)))
    together = getattr(spec_class, 'combinations', {})
    if together:
        lines += ['', 'Checked together, at start-up and on every change: %s.'
                  % '; '.join(together)]
    return '\n'.join(lines) + '\n'


# -- configuration tables ---------------------------------------------------------------------
def docstring_attributes(cls):
    """Return ``{name: (type, description)}`` of the numpydoc Attributes section of ``cls``.

    An entry ``a, b : float`` describes both ``a`` and ``b``.
    """
    lines = inspect.cleandoc(cls.__doc__ or '').splitlines()
    out, names, in_section = {}, [], False
    for i, line in enumerate(lines):
        underlined = i + 1 < len(lines) and lines[i + 1].strip() \
            and set(lines[i + 1].strip()) == {'-'}
        if underlined:
            in_section, names = line.strip() == 'Attributes', []
            continue
        if not in_section or (line.strip() and set(line.strip()) == {'-'}):
            continue
        if line and not line[0].isspace():
            entry, _, kind = line.partition(' : ')
            names = [n.strip() for n in entry.split(',')]
            for name in names:
                out[name] = (kind.strip(), '')
        elif line.strip():
            for name in names:
                kind, text = out[name]
                out[name] = (kind, (text + ' ' + line.strip()).strip())
    return out


def render_config(dotted):
    """Return the markdown table of configuration dataclass ``dotted`` (docstring + defaults)."""
    _, cls = _load_class(dotted)
    described = docstring_attributes(cls)
    lines = ['| field | type | default | description |', '|---|---|---|---|']
    for item in fields(cls):
        if item.name not in described or not described[item.name][1]:
            raise DocsError('%s: field %r is not described in the Attributes section of its '
                            'docstring' % (dotted, item.name))
        if item.default is not MISSING:
            default = item.default
        elif item.default_factory is not MISSING:
            default = item.default_factory()
        else:
            raise DocsError('%s.%s has no default' % (dotted, item.name))
        kind, text = described[item.name]
        lines.append('| `%s` | %s | %s | %s |' % (
            item.name, cell_text(kind), cell_text(format_default(default)),
            cell_text(_unrest(text))))
    return '\n'.join(lines) + '\n'


def _unrest(text):
    """Turn reST literals (````x````) and roles (``:class:`X```) into markdown code."""
    text = re.sub(r':\w+:`~?([^`]+)`', r'`\1`', text)
    return text.replace('``', '`')


# -- results tables ---------------------------------------------------------------------------
def load_table_specs(root):
    """Return the table specs of ``docs/tables.yaml`` under ``root`` (a dict by name)."""
    path = os.path.join(root, TABLE_SPECS)
    if not os.path.exists(path):
        raise DocsError('no table specs: %s is missing' % TABLE_SPECS)
    with open(path) as stream:
        specs = yaml.safe_load(stream) or {}
    if not isinstance(specs, dict):
        raise DocsError('%s must map table names to specs' % TABLE_SPECS)
    return specs


def load_json(root, source, cache):
    """Return the parsed JSON file ``source`` (relative to ``root``), cached."""
    if source not in cache:
        path = os.path.join(root, source)
        if not os.path.exists(path):
            raise DocsError('%s is missing (the table needs it; run the command named in '
                            'its spec)' % source)
        with open(path) as stream:
            cache[source] = json.load(stream)
    return cache[source]


def split_path(path):
    """Return the keys of a JSON path: a list as given, or a dot-separated string split."""
    if isinstance(path, list):
        return [str(p) for p in path]
    return str(path).split('.')


def lookup(document, keys, source):
    """Return ``document[k0][k1]...``; a missing key raises :class:`DocsError` naming it."""
    value = document
    for depth, key in enumerate(keys):
        if isinstance(value, dict) and key in value:
            value = value[key]
        elif isinstance(value, list) and re.fullmatch(r'-?\d+', key) \
                and -len(value) <= int(key) < len(value):
            value = value[int(key)]
        else:
            there = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise DocsError('%s has no key %r (missing %r under %r; found there: %s)' % (
                source, '.'.join(keys), key, '.'.join(keys[:depth]) or '(top)', there))
    return value


def format_value(value, spec, where):
    """Return one JSON value formatted as a cell spec says (lists element-wise)."""
    if isinstance(value, list):
        return spec.get('join', ', ').join(format_value(v, spec, where) for v in value)
    if isinstance(value, dict):
        return spec.get('join', ', ').join('%s %s' % (k, format_value(v, spec, where))
                                           for k, v in value.items())
    if value is None:
        if 'if_null' not in spec:
            raise DocsError('%s is null and the spec gives no text for null (if_null)' % where)
        return spec['if_null']
    if isinstance(value, bool):
        return spec.get('if_true', 'yes') if value else spec.get('if_false', '**no**')
    if isinstance(value, (int, float)):
        if value != value:  # NaN
            raise DocsError('%s is NaN' % where)
        if not isinstance(value, bool) and 'scale' in spec:
            value = value * spec['scale']
        number = spec.get('format', '{:.3g}')
        text = number.format(value)
        if spec.get('thousands'):
            text = text.replace(',', '\u202f')
        return text
    return str(value)


def render_cell(cell, key, default_source, root, cache, where):
    """Return the text of one cell spec for row ``key``.

    A cell spec has either ``text`` (literal, not a measurement) or ``path`` /
    ``paths`` (JSON paths; ``{key}`` in a path is the row's key), with an
    optional ``template`` (``'{0} ({1}–{2})'``) combining the formatted
    values, ``format`` (a Python format string, default ``'{:.3g}'``),
    ``scale`` (a factor applied first), ``thousands`` (thin-space thousands
    separators for ``{:,}``), ``if_null`` (the text of a JSON null; without it
    a null is an error; a cell of several paths that are all null is that text
    once), ``if_missing`` (the text of a value whose key is absent, e.g. an arm
    not run in one world; without it a missing key is an error), ``if_true`` /
    ``if_false``, ``at_most`` /
    ``at_least`` (the cell shows whether the value meets the bound, see
    :func:`compare`), ``source`` (another JSON file) and ``join`` (for lists
    and objects).
    """
    if 'text' in cell:
        return str(cell['text'])
    source = cell.get('source', default_source)
    if source is None:
        raise DocsError('%s: no source JSON for this cell' % where)
    paths = cell.get('paths', [cell['path']] if 'path' in cell else None)
    if not paths:
        raise DocsError('%s: a cell needs text, path or paths' % where)
    document = load_json(root, source, cache)
    formats = cell.get('formats', [cell.get('format', '{:.3g}')] * len(paths))
    if len(formats) != len(paths):
        raise DocsError('%s: %d formats for %d paths' % (where, len(formats), len(paths)))
    values, raw = [], []
    for path, number in zip(paths, formats):
        keys = [k.replace('{key}', str(key)) for k in split_path(path)]
        try:
            value = lookup(document, keys, source)
        except DocsError:
            if 'if_missing' not in cell:
                raise
            values.append(str(cell['if_missing']))
            raw.append(ABSENT)
            continue
        raw.append(value)
        where_value = '%s: %s %s' % (where, source, '.'.join(keys))
        if 'at_most' in cell or 'at_least' in cell:
            value = compare(value, cell, document, source, key, where_value)
        values.append(format_value(value, dict(cell, format=number), where_value))
    if len(raw) > 1 and 'if_null' in cell and all(v is None for v in raw):
        return str(cell['if_null'])
    if len(raw) > 1 and 'if_missing' in cell and all(v is ABSENT for v in raw):
        return str(cell['if_missing'])
    template = cell.get('template', ' / '.join('{%d}' % i for i in range(len(values))))
    return template.format(*values)


def compare(value, cell, document, source, key, where):
    """Return whether ``value`` meets the cell's ``at_most`` / ``at_least`` bound.

    A bound is a number or a JSON path (in the same file). A list meets it
    when every element does; a null (e.g. never settled) never meets it.
    """
    bounds = []
    for name in ('at_most', 'at_least'):
        if name in cell:
            bound = cell[name]
            if isinstance(bound, (str, list)):
                keys = [k.replace('{key}', str(key)) for k in split_path(bound)]
                bound = lookup(document, keys, source)
            if not isinstance(bound, (int, float)) or isinstance(bound, bool):
                raise DocsError('%s: the bound %s is not a number: %r' % (where, name, bound))
            bounds.append((name, bound))
    values = value if isinstance(value, list) else [value]
    for v in values:
        if v is None:
            return False
        if not isinstance(v, (int, float)) or v != v:
            raise DocsError('%s: cannot compare %r with a bound' % (where, v))
        for name, bound in bounds:
            if (name == 'at_most' and v > bound) or (name == 'at_least' and v < bound):
                return False
    return True


def check_keys(spec, allowed, where):
    """Raise :class:`DocsError` if ``spec`` has a key outside ``allowed`` (a typo)."""
    if not isinstance(spec, dict):
        raise DocsError('%s: expected a mapping, got %r' % (where, spec))
    unknown = sorted(str(k) for k in spec if k not in allowed)
    if unknown:
        raise DocsError('%s: unknown spec keys %s (known: %s)' % (
            where, unknown, ', '.join(allowed)))


def render_table(name, spec, root, cache=None):
    """Return the markdown of results table ``name`` from its spec.

    Spec keys: ``source`` (default JSON), ``command`` (what writes it),
    ``row_header`` (the first column's header; omit for no label column),
    ``columns`` (list of ``{header, ...cell spec}``), ``rows`` (list of
    ``{label, key, cells: {header: cell spec}}``: ``key`` fills ``{key}`` in
    the column paths; cell-spec keys given on the row apply to all its cells,
    ``cells`` overrides single columns),
    ``note`` (text after the source line).
    """
    cache = {} if cache is None else cache
    for required in ('columns', 'rows', 'command'):
        if required not in spec:
            raise DocsError('table %r: the spec has no %r' % (name, required))
    check_keys(spec, TABLE_KEYS, 'table %r' % name)
    for column in spec['columns']:
        check_keys(column, COLUMN_KEYS + CELL_KEYS, 'table %r, a column' % name)
    for row in spec['rows']:
        where = 'table %r, row %r' % (name, row.get('key', row.get('label')))
        check_keys(row, ROW_KEYS + CELL_KEYS, where)
        for header, cell in row.get('cells', {}).items():
            check_keys(cell, CELL_KEYS, '%s, column %r' % (where, header))
    headers = [str(c['header']) for c in spec['columns']]
    label = spec.get('row_header')
    lines = ['| %s |' % ' | '.join(([label] if label is not None else []) + headers),
             '|%s|' % '|'.join(['---'] * (len(headers) + (label is not None)))]
    sources = []
    for row in spec['rows']:
        key = row.get('key', row.get('label'))
        overrides = row.get('cells', {})
        unknown = set(overrides) - set(headers)
        if unknown:
            raise DocsError('table %r, row %r: no column %s' % (name, key, sorted(unknown)))
        cells = [] if label is None else [cell_text(row.get('label', key))]
        row_cell = {k: v for k, v in row.items() if k in CELL_KEYS}
        for column, header in zip(spec['columns'], headers):
            override = dict(row_cell, **overrides.get(header, {}))
            cell = dict(column, **override)
            if override and 'text' not in override and ('path' in override
                                                        or 'paths' in override):
                cell.pop('text', None)
            if 'path' in override:
                cell.pop('paths', None)
            if 'paths' in override:
                cell.pop('path', None)
            source = row.get('source', spec.get('source'))
            cell_source = cell.get('source', source)
            if cell_source and 'text' not in cell and cell_source not in sources:
                sources.append(cell_source)
            where = 'table %r, row %r, column %r' % (name, key, header)
            cells.append(cell_text(render_cell(cell, key, source, root, cache, where)))
        lines.append('| %s |' % ' | '.join(cells))
    command = spec['command']
    line = 'Source: %s, written by `%s`.' % (', '.join('`%s`' % s for s in sources), command)
    if spec.get('note'):
        line += ' ' + spec['note'].strip()
    return '\n'.join(lines) + '\n\n' + line + '\n'


# -- blocks -----------------------------------------------------------------------------------
def render_block(name, root, specs, cache):
    """Return the body of the generated block called ``name``."""
    kind, _, argument = name.partition(' ')
    if kind == 'parameters':
        return render_parameters(argument.strip())
    if kind == 'config':
        return render_config(argument.strip())
    if kind == 'table':
        table = argument.strip()
        if table not in specs:
            raise DocsError('no table spec %r in %s' % (table, TABLE_SPECS))
        return render_table(table, specs[table], root, cache)
    raise DocsError('unknown kind of generated block %r (parameters, config, table)' % name)


def check_markers(text, path):
    """Raise :class:`DocsError` unless every BEGIN marker has its END, unnested."""
    open_name = None
    for match in MARKER.finditer(text):
        edge, name = match.groups()
        if edge == 'BEGIN':
            if open_name is not None:
                raise DocsError('%s: block %r begins inside %r' % (path, name, open_name))
            open_name = name
        else:
            if open_name != name:
                raise DocsError('%s: END of %r without its BEGIN' % (path, name))
            open_name = None
    if open_name is not None:
        raise DocsError('%s: block %r has no END marker' % (path, open_name))


def render_text(text, root, specs, cache=None, path='?'):
    """Return ``text`` with every generated block rendered afresh."""
    check_markers(text, path)
    cache = {} if cache is None else cache

    def replace(match):
        body = render_block(match.group('name'), root, specs, cache)
        return match.group('begin') + body + match.group('end')
    return BLOCK.sub(replace, text)


def block_names(text):
    """Return the names of the generated blocks in ``text``, in order."""
    return [m.group('name') for m in BLOCK.finditer(text)]


def stale_blocks(root=None):
    """Return ``[(path, block name)]`` of every block whose text differs from its rendering."""
    root = root or repository_root()
    specs, cache, stale = load_table_specs(root), {}, []
    for path in doc_paths(root):
        with open(os.path.join(root, path)) as stream:
            text = stream.read()
        rendered = render_text(text, root, specs, cache, path)
        if rendered != text:
            old = {m.group('name'): m.group('body') for m in BLOCK.finditer(text)}
            new = {m.group('name'): m.group('body') for m in BLOCK.finditer(rendered)}
            stale += [(path, name) for name in old if old[name] != new[name]]
    return stale


def render_all(root=None):
    """Rewrite every generated block under ``root``; return the paths changed."""
    root = root or repository_root()
    specs, cache, changed = load_table_specs(root), {}, []
    for path in doc_paths(root):
        full = os.path.join(root, path)
        with open(full) as stream:
            text = stream.read()
        rendered = render_text(text, root, specs, cache, path)
        if rendered != text:
            with open(full, 'w') as stream:
                stream.write(rendered)
            changed.append(path)
    return changed


def main(argv=None):
    """Render the docs' generated blocks, or check them (``--check``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true',
                        help='change nothing; exit 1 if a block differs from its sources')
    parser.add_argument('--root', default=None, help='repository root (default: this one)')
    args = parser.parse_args(argv)
    try:
        if args.check:
            stale = stale_blocks(args.root)
            for path, name in stale:
                print('%s: generated block %r is stale (run make docs)' % (path, name))
            return 1 if stale else 0
        for path in render_all(args.root):
            print('rendered %s' % path)
    except DocsError as error:
        print('error: %s' % error, file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
