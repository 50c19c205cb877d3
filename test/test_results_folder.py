"""Smoke runs never replace the committed results: ``--quick`` writes to a temporary folder.

Each experiment's ``main`` is run with its ``run`` replaced by a recorder, so
only the argument handling is exercised (the runs themselves are tested
elsewhere).
"""

import os
import tempfile

import pytest

from visuomotor_ros.experiments import (accuracy, adaptation, convergence, harness,
                                        servo_benchmark)


def test_results_folder_rules():
    folder = harness.results_folder(None, True, 'quick')
    assert os.path.isdir(folder) and os.path.dirname(folder) == tempfile.gettempdir()
    assert os.path.basename(folder).startswith('quick-') and not os.listdir(folder)
    assert harness.results_folder(None, True, 'quick') != folder, 'a new folder each run'
    assert harness.results_folder('mine', True, 'quick') == 'mine'
    assert harness.results_folder(None, False, 'full') == harness.RESULTS == 'results'
    os.rmdir(folder)


class Recorder:
    """Stands in for an experiment's ``run``: records where it would write."""

    def __init__(self, position, keyword, value):
        self.position, self.keyword, self.value, self.folders = position, keyword, value, []

    def __call__(self, *args, **kwargs):
        self.folders.append(kwargs[self.keyword] if self.keyword in kwargs
                            else args[self.position])
        return self.value


def _summary():
    return {'summary': {}, 'goals_met': {}}


EXPERIMENTS = {
    # module: (run's results position, keyword, what run returns)
    'convergence': (convergence, 3, 'results', _summary()),
    'adaptation': (adaptation, 4, 'results', _summary()),
    'accuracy': (accuracy, 4, 'results', (None, None)),
    'servo_benchmark': (servo_benchmark, 1, 'results', {'summary': {}, 'goals_met': {}}),
}


@pytest.mark.parametrize('name', sorted(EXPERIMENTS))
@pytest.mark.parametrize('argv, where', [(['--quick'], 'temporary'),
                                         (['--quick', '--results', 'RESULTS'], 'given')])
def test_quick_runs_write_to_a_temporary_folder_unless_told(name, argv, where, monkeypatch,
                                                            tmp_path):
    module, position, keyword, value = EXPERIMENTS[name]
    recorder = Recorder(position, keyword, value)
    monkeypatch.setattr(module, 'run', recorder)
    for helper in ('print_summary', 'table'):
        if hasattr(module, helper):
            monkeypatch.setattr(module, helper, lambda *args: [])
    argv = [str(tmp_path / 'given') if a == 'RESULTS' else a for a in argv]
    module.main(argv)
    folder, = recorder.folders
    if where == 'given':
        assert folder == str(tmp_path / 'given')
    else:
        assert os.path.abspath(folder) != os.path.abspath(harness.RESULTS)
        assert os.path.dirname(folder) == tempfile.gettempdir(), folder
        os.rmdir(folder)
