"""Learner files of format 2 written by earlier code load, answer as then and save back unchanged.

``test/data/learner_v2_{extended,hybrid}.npz`` were saved by the learner of
commit 4636395 (before persistence moved to ``core.persistence`` and the
tiles to ``core.tile_learner``), with the settings, states and answers of
``learner_v2_expected.json``: an extended learner of one tiling (tiles
bootstrapped and tiles still collecting samples) and a hybrid one (rig model
and residual field), each after 60 frames of the synthetic rig with 2
targets. The bad files a loader must refuse are ``test_model_files.py``'s;
writes that fail or are killed mid-way ``test_learner.py``'s and
``test_learner_faults.py``'s.
"""

import json
import os

import numpy as np
import pytest

from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data')
with open(os.path.join(DATA, 'learner_v2_expected.json')) as _stream:
    EXPECTED = json.load(_stream)


def arrays_of(path):
    """Return every array of the ``.npz`` at ``path``."""
    with np.load(path, allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}


@pytest.mark.parametrize('name', sorted(EXPECTED))
def test_a_format_2_file_of_earlier_code_loads_answers_as_then_and_saves_back_unchanged(
        name, tmp_path):
    expected = EXPECTED[name]
    path = os.path.join(DATA, 'learner_v2_%s.npz' % name)
    # The rig model's settings as saved (their defaults may have changed since).
    saved = json.loads(str(arrays_of(path)['config']))
    learner = VisuomotorLearner(LearnerConfig(**dict(expected['config'], rig=saved['rig'])))
    learner.load(path)
    assert vars(learner.stats) == expected['stats']
    assert len(learner.queue) == expected['queue']
    held, active = learner.tile_counts()
    assert [held, active.tolist()] == expected['tile_counts']
    for state, theta, sigma, tiles in zip(expected['states'], expected['parameters'],
                                          expected['sigma_px'], expected['tiles']):
        confidence = learner.confidence(np.array(state))
        assert confidence.tiles.tolist() == tiles
        if learner.rig is None:
            np.testing.assert_array_equal(confidence.parameters, theta)
            np.testing.assert_array_equal(confidence.sigma_px, sigma)
        else:
            # The rig model's numerics are core.rig's: the file's state, not its
            # arithmetic, is what this test holds to the last bit (the re-save below).
            # The answers of then triangulated with 5 Gauss-Newton steps, which left
            # these points 1.2e-11 m short of the ML point (the parameters 4.5e-11
            # relative off); now the steps go on to convergence (10 at most).
            np.testing.assert_allclose(confidence.parameters, theta, rtol=1e-10, atol=0.0)
            np.testing.assert_allclose(confidence.sigma_px, sigma, rtol=1e-10, atol=0.0)
    if learner.rig is None:
        assert np.isfinite(expected['parameters']).any() and np.isnan(expected['parameters']).any()
    else:
        assert learner.rig.observable and learner.field.observations
    copy = str(tmp_path / 'again.npz')
    learner.save(copy)
    old, new = arrays_of(path), arrays_of(copy)
    assert sorted(old) == sorted(new)
    for key in old:
        assert old[key].dtype == new[key].dtype, key
        np.testing.assert_array_equal(old[key], new[key], err_msg=key)
