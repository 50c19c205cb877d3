"""The docs: generated tables agree with their sources, the quick start agrees with the nodes.

Every parameter table and results table of README.md and docs/*.md is
rendered by ``visuomotor_ros.docs`` from the nodes' parameter specs and the
committed ``results/*.json``; these tests render again and compare, so a
spec or a JSON that changed without ``make docs`` fails here. The quick
start's commands are checked against the nodes' own names, services,
parameters and topics.
"""

from dataclasses import dataclass, fields, is_dataclass
import importlib
import json
import os
import re
import shlex

import pytest
import yaml

from visuomotor_ros import docs
from visuomotor_ros.nodes.common import check_value, param

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NODES_DIR = os.path.join(ROOT, 'visuomotor_ros', 'nodes')
#: Files the docs link to before the command that writes them has run.
PENDING_LINKS = {'results/demo_overlay.png'}


def read(path):
    with open(os.path.join(ROOT, path)) as stream:
        return stream.read()


def outside_blocks(text):
    """Return ``text`` with every generated block's body removed."""
    return docs.BLOCK.sub(lambda m: m.group('begin') + m.group('end'), text)


def node_modules():
    """Return ``{node name: module}`` of every node in visuomotor_ros/nodes/."""
    out = {}
    for name in sorted(os.listdir(NODES_DIR)):
        if not name.endswith('.py') or name in ('__init__.py', 'common.py'):
            continue
        source = read(os.path.join('visuomotor_ros', 'nodes', name))
        match = re.search(r"super\(\).__init__\('(\w+)'", source)
        if match:
            out[match.group(1)] = importlib.import_module('visuomotor_ros.nodes.' + name[:-3])
    return out


def parameter_classes(module):
    """Return the node parameter dataclasses defined in ``module``, bases of others excluded."""
    found = [c for c in vars(module).values()
             if isinstance(c, type) and is_dataclass(c) and c.__module__ == module.__name__
             and any(f.metadata for f in fields(c))]
    return [c for c in found if not any(c is not o and issubclass(o, c) for o in found)]


def spec_class_of(node):
    """Return the one parameter dataclass of node ``node`` (by its ROS name)."""
    module = node_modules()[node]
    classes = parameter_classes(module)
    assert len(classes) == 1, '%s: expected one parameter dataclass, found %s' % (
        node, [c.__name__ for c in classes])
    return module, classes[0]


# -- the generated blocks ---------------------------------------------------------------------
def test_every_generated_block_matches_its_source():
    stale = docs.stale_blocks(ROOT)
    assert not stale, ('generated blocks differ from their specs or results/*.json; run '
                       '`make docs`: %s' % stale)


def test_the_docs_have_generated_blocks_and_every_table_spec_is_used():
    names = [n for path in docs.doc_paths(ROOT) for n in docs.block_names(read(path))]
    assert sum(n.startswith('table ') for n in names) >= 10
    specs = docs.load_table_specs(ROOT)
    unused = sorted(set(specs) - {n.split(' ', 1)[1] for n in names if n.startswith('table ')})
    assert not unused, 'table specs in docs/tables.yaml without a block: %s' % unused


def test_every_node_parameter_spec_and_the_learner_config_have_a_generated_table():
    text = read('docs/nodes.md')
    nodes = node_modules()
    assert {'bridge', 'tracker', 'learner', 'servo'} <= set(nodes)
    for node, module in nodes.items():
        for spec_class in parameter_classes(module):
            name = 'parameters %s.%s' % (module.__name__, spec_class.__name__)
            assert name in docs.block_names(text), 'docs/nodes.md has no block %r' % name
    configs = [n for path in docs.doc_paths(ROOT) for n in docs.block_names(read(path))]
    assert 'config visuomotor_ros.core.learner.LearnerConfig' in configs


def test_no_parameter_table_is_written_by_hand():
    for path in docs.doc_paths(ROOT):
        for line in outside_blocks(read(path)).splitlines():
            if line.startswith('|') and re.search(r'\|\s*defaults?\b', line):
                pytest.fail('%s: a hand-written table with defaults: %s '
                            '(generate it from the spec instead)' % (path, line))


def test_the_readme_is_at_most_200_lines():
    assert len(read('README.md').splitlines()) <= 200


def test_no_measured_figure_lives_in_the_readme_prose():
    # Measurements are rendered from results/*.json; the prose holds none.
    units = r'\d[\d.,]*\s?(?:µs|ms|MB|px|mm|%)'
    for line in outside_blocks(read('README.md')).splitlines():
        if re.search(units, line):
            pytest.fail('README.md: a measured figure outside a generated table: %s' % line)


def heading_anchors(text):
    """Return the anchors GitHub gives the headings of a markdown text."""
    anchors = set()
    for heading in re.findall(r'^#+ (.+)$', outside_code(text), re.M):
        slug = re.sub(r'[^\w\- ]', '', heading.strip().lower().replace('`', ''))
        anchors.add(slug.replace(' ', '-'))
    return anchors


def outside_code(text):
    """Return ``text`` without its fenced code blocks."""
    return re.sub(r'```.*?```', '', text, flags=re.S)


def test_links_between_pages_resolve():
    for path in docs.doc_paths(ROOT):
        folder = os.path.dirname(path)
        for target, anchor in re.findall(r'\]\(([^)#\s]*)(?:#([^)]*))?\)', read(path)):
            if '://' in target:
                continue
            resolved = os.path.normpath(os.path.join(folder, target)) if target else path
            if resolved in PENDING_LINKS:
                continue
            assert os.path.exists(os.path.join(ROOT, resolved)), '%s links to %s' % (
                path, target)
            if anchor:
                assert anchor in heading_anchors(read(resolved)), '%s links to %s#%s' % (
                    path, target, anchor)


def test_cited_tests_exist():
    cited = set()
    for path in docs.doc_paths(ROOT):
        cited |= set(re.findall(r'(test/\w+\.py)::(\w+)', read(path)))
    assert len(cited) >= 30
    for file_name, test_name in sorted(cited):
        assert os.path.exists(os.path.join(ROOT, file_name)), file_name
        assert re.search(r'def %s\b' % test_name, read(file_name)), '%s::%s' % (
            file_name, test_name)


# -- the quick start --------------------------------------------------------------------------
def quick_start_commands():
    """Return the ``ros2`` commands of the README's quick-start block, as argument lists."""
    text = read('README.md')
    section = text[text.index('## Quick start'):]
    block = re.search(r'```bash\n(.*?)```', section, re.S).group(1)
    commands = []
    for line in block.splitlines():
        for part in re.split(r'&&|;', line.split('#', 1)[0]):
            words = shlex.split(part.replace('&', ' '))
            if words[:1] == ['ros2']:
                commands.append(words)
    return commands


def test_the_quick_start_runs_the_servo_loop_in_order():
    verbs = [' '.join(c[:3]) for c in quick_start_commands()]
    order = ['ros2 launch visuomotor_ros', 'ros2 service call', 'ros2 param set',
             'ros2 topic echo']
    positions = [next(i for i, v in enumerate(verbs) if v.startswith(o)) for o in order]
    assert positions == sorted(positions), verbs
    modes = [c[5] for c in quick_start_commands() if c[1:3] == ['param', 'set']
             and c[4] == 'mode']
    assert 'explore' in modes and modes[-1] == 'servo', modes
    text = read('README.md')
    assert text.index('colcon build') < text.index('ros2 launch visuomotor_ros sim.launch.py')


def test_the_quick_start_names_what_the_nodes_declare():
    topics = {'/diagnostics', '/clock'}
    for node in node_modules():
        _, spec_class = spec_class_of(node)
        topics |= {'/' + f.default for f in fields(spec_class) if f.name.endswith('_topic')}
    checked = 0
    for words in quick_start_commands():
        if words[1] == 'launch':
            assert words[2] == 'visuomotor_ros'
            assert os.path.exists(os.path.join(ROOT, 'launch', words[3])), words
        elif words[1:3] == ['param', 'set']:
            # ros2 param set reads the value as YAML: 1 is an integer, 1.0 a double
            node, name, value = words[3].lstrip('/'), words[4], yaml.safe_load(words[5])
            module, spec_class = spec_class_of(node)
            item = {f.name: f for f in fields(spec_class)}[name]
            assert not docs.parameter_descriptor(item).read_only, words
            assert type(value) is type(item.default), (words, type(item.default))
            assert check_value(item, value) == '', check_value(item, value)
        elif words[1:3] == ['service', 'call']:
            node, _, service = words[3].lstrip('/').partition('/')
            package, _, type_name = words[4].split('/')
            source = read(os.path.join('visuomotor_ros', 'nodes', '%s.py' % node))
            assert re.search(r"create_service\(%s, '~/%s'" % (type_name, service), source), words
            assert 'from %s.srv import' % package in source, words
        elif words[1:3] == ['topic', 'echo']:
            assert words[3] in topics, words
        else:
            pytest.fail('the quick start runs a command this test does not check: %s' % words)
        checked += 1
    assert checked >= 6


# -- the renderer -----------------------------------------------------------------------------
def write(root, path, text):
    full = os.path.join(root, path)
    os.makedirs(os.path.dirname(full), exist_ok=True)
    with open(full, 'w') as stream:
        stream.write(text)


SPEC = '''
arms:
  source: results/run.json
  command: python -m run
  row_header: arm
  columns:
    - {header: settle, path: 'summary.{key}.settle_updates.median', format: '{:.0f}',
       if_null: never}
    - {header: error, paths: ['summary.{key}.error.median', 'summary.{key}.error.max'],
       format: '{:.2f}', template: '{0} (max {1})'}
    - {header: goal met, path: 'summary.{key}.settle_updates.median', at_most: goal}
  rows:
    - {label: paper, key: paper}
    - {label: rig model, key: rig}
'''


def tiny_repository(root, summary):
    write(root, 'docs/tables.yaml', SPEC)
    write(root, 'results/run.json', json.dumps({'goal': 150, 'summary': summary}))
    write(root, 'docs/page.md', 'Intro.\n\n<!-- BEGIN GENERATED: table arms -->\n'
          '<!-- END GENERATED: table arms -->\n\nEnd.\n')


SUMMARY = {'paper': {'settle_updates': {'median': 500.0}, 'error': {'median': 0.5, 'max': 0.9}},
           'rig': {'settle_updates': {'median': None}, 'error': {'median': 0.2, 'max': 0.3}}}


def test_a_table_that_disagrees_with_its_json_is_stale_until_rendered(tmp_path):
    root = str(tmp_path)
    tiny_repository(root, SUMMARY)
    assert docs.stale_blocks(root) == [('docs/page.md', 'table arms')]
    assert docs.render_all(root) == ['docs/page.md']
    assert docs.stale_blocks(root) == []
    text = read_from(root, 'docs/page.md')
    assert '| paper | 500 | 0.50 (max 0.90) | **no** |' in text
    assert '| rig model | never | 0.20 (max 0.30) | **no** |' in text
    assert 'Source: `results/run.json`, written by `python -m run`.' in text
    assert text.startswith('Intro.') and text.endswith('End.\n')
    changed = json.loads(json.dumps(SUMMARY))
    changed['paper']['settle_updates']['median'] = 120.0
    write(root, 'results/run.json', json.dumps({'goal': 150, 'summary': changed}))
    assert docs.stale_blocks(root) == [('docs/page.md', 'table arms')]
    assert docs.main(['--check', '--root', root]) == 1
    docs.render_all(root)
    assert '| paper | 120 | 0.50 (max 0.90) | yes |' in read_from(root, 'docs/page.md')
    assert docs.main(['--check', '--root', root]) == 0


def read_from(root, path):
    with open(os.path.join(root, path)) as stream:
        return stream.read()


def test_a_row_is_one_line_of_spec(tmp_path):
    root = str(tmp_path)
    summary = dict(SUMMARY, hybrid={'settle_updates': {'median': 90.0},
                                    'error': {'median': 0.1, 'max': 0.2}})
    tiny_repository(root, summary)
    write(root, 'docs/tables.yaml', SPEC + '    - {label: hybrid, key: hybrid}\n')
    docs.render_all(root)
    assert '| hybrid | 90 | 0.10 (max 0.20) | yes |' in read_from(root, 'docs/page.md')


@pytest.mark.parametrize('summary, message', [
    ({'paper': SUMMARY['paper']}, "no key 'summary.rig.settle_updates.median' (missing 'rig'"),
    ({'paper': SUMMARY['paper'], 'rig': {'settle': {}, 'error': {}}},
     "missing 'settle_updates' under 'summary.rig'"),
])
def test_a_missing_key_fails_loudly_with_its_name(tmp_path, summary, message):
    root = str(tmp_path)
    tiny_repository(root, summary)
    with pytest.raises(docs.DocsError, match=re.escape(message)):
        docs.stale_blocks(root)
    assert docs.main(['--root', root]) == 2


def test_an_absent_arm_is_its_if_missing_text_and_an_all_null_cell_its_if_null_text(tmp_path):
    root = str(tmp_path)
    summary = dict(SUMMARY, tiles={'settle_updates': {'median': None},
                                   'error': {'median': None, 'max': None}})
    tiny_repository(root, summary)
    spec = SPEC.replace("template: '{0} (max {1})'}",
                        "template: '{0} (max {1})', if_null: none, if_missing: '—'}")
    write(root, 'docs/tables.yaml', spec + '    - {label: tiles, key: tiles}\n')
    docs.render_all(root)
    text = read_from(root, 'docs/page.md')
    assert '| tiles | never | none | **no** |' in text
    assert '| rig model | never | 0.20 (max 0.30) | **no** |' in text
    # the goal column has no if_missing: the absent arm still fails there, naming its key
    write(root, 'docs/tables.yaml', spec + '    - {label: hybrid, key: hybrid, cells: '
          '{settle: {if_missing: not run}, goal met: {text: x}}}\n')
    docs.render_all(root)
    assert '| hybrid | not run | — | x |' in read_from(root, 'docs/page.md')
    write(root, 'docs/tables.yaml', spec + '    - {label: hybrid, key: hybrid}\n')
    with pytest.raises(docs.DocsError, match=re.escape("no key 'summary.hybrid.settle_updates")):
        docs.render_all(root)


def test_a_missing_file_a_null_without_text_and_a_missing_spec_fail_loudly(tmp_path):
    root = str(tmp_path)
    tiny_repository(root, SUMMARY)
    os.remove(os.path.join(root, 'results/run.json'))
    with pytest.raises(docs.DocsError, match='results/run.json is missing'):
        docs.render_all(root)
    tiny_repository(root, SUMMARY)
    write(root, 'docs/tables.yaml', SPEC.replace('if_null: never', 'format: "{:.0f}"'))
    with pytest.raises(docs.DocsError, match='settle_updates.median is null'):
        docs.render_all(root)
    write(root, 'docs/tables.yaml', SPEC.replace('if_null: never', 'if_nul: never'))
    with pytest.raises(docs.DocsError, match=r"unknown spec keys \['if_nul'\]"):
        docs.render_all(root)
    write(root, 'docs/page.md', '<!-- BEGIN GENERATED: table nothing -->\n'
          '<!-- END GENERATED: table nothing -->\n')
    with pytest.raises(docs.DocsError, match="no table spec 'nothing'"):
        docs.render_all(root)
    write(root, 'docs/page.md', '<!-- BEGIN GENERATED: table arms -->\n')
    with pytest.raises(docs.DocsError, match='has no END marker'):
        docs.render_all(root)


@dataclass(frozen=True)
class FakeParams:
    """Parameters of a node that does not exist (the renderer's test)."""

    rate: float = param(30.0, 'loop rate (Hz)', 1.0, 100.0)
    mode: str = param('fast', 'how to run', choices=('fast', 'slow'), read_only=False)
    points: tuple = param((), 'points to track', constraints='a multiple of 4 values')


@dataclass(frozen=True)
class FakeConfig:
    """A configuration.

    Attributes
    ----------
    width, height : int
        Image size (px).
    gain : float
        Controller gain.
    """

    width: int = 640
    height: int = 480
    gain: float = 0.5


@dataclass(frozen=True)
class UndocumentedConfig:
    """A configuration whose field ``gain`` is not described."""

    gain: float = 0.5


def test_parameter_and_config_tables_come_from_the_specs():
    table = docs.render_parameters(__name__ + '.FakeParams')
    assert '| `rate` | double | `30.0` | 1.0 – 100.0 |  | loop rate (Hz) |' in table
    assert '| `mode` | string | `fast` | one of: fast, slow | live | how to run |' in table
    assert '| `points` | double[] | `[]` | a multiple of 4 values |  | points to track |' in table
    config = docs.render_config(__name__ + '.FakeConfig')
    assert '| `height` | int | `480` | Image size (px). |' in config
    assert '| `gain` | float | `0.5` | Controller gain. |' in config
    with pytest.raises(docs.DocsError, match="field 'gain' is not described"):
        docs.render_config(__name__ + '.UndocumentedConfig')
    with pytest.raises(docs.DocsError, match='no dataclass Missing'):
        docs.render_parameters(__name__ + '.Missing')
