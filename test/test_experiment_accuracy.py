"""Experiments 3 and 4 (Fig. 7, Fig. 8, Table I): the protocol, a short run, the reports.

The short run (one seed, 40 motions, ~140 frames: the learner has just
bootstrapped the four initial states) checks what holds for any seed: the
protocol's ground truth is exact, the tracker sets a floor far below the
learned function's error, the estimated translation error is a fraction of
the motion, Table I's error is bounded, and the paper's algebraic estimator
(same frames) is worse than ours. The converged figures come from the full
command (README), not from here.
"""

import json
import os

import numpy as np
import pytest

from visuomotor_ros.core import geometry
from visuomotor_ros.experiments import accuracy
from visuomotor_ros.experiments.harness import SimulatedRobot

SEED = 4


@pytest.fixture(scope='module')
def short_run():
    return accuracy.run_seed(SEED, 40, progress=False)


def test_protocol_is_exact_with_true_parameters():
    """Exact parameters and noise-free states: H^ equals the FK motion, reprojection is exact."""
    robot = SimulatedRobot(seed=SEED)
    try:
        E1 = robot.home
        thetas, initial = accuracy.exact_parameters(robot, E1)
        for _ in range(3):
            Ek = robot.random_goal(0.3, 0.10, list(accuracy.TARGETS))
            H = geometry.invert_transform(Ek) @ E1
            assert np.linalg.norm(H[:3, 3]) > 0.005   # a real motion, not the home pose
            current = np.array([robot.true_state(t, Ek) for t in accuracy.TARGETS])
            m = accuracy.measure(thetas, initial, current, H)
            assert m['translation'].max() < 1e-8
            assert np.abs(m['orientation']).max() < 1e-8
            assert np.abs(m['image']).max() < 1e-6
            assert np.abs(m['fk_prediction']).max() < 1e-6
            # The protocol is not blind: the reverse motion gives a large error.
            wrong = accuracy.measure(thetas, initial, current, geometry.invert_transform(H))
            assert np.abs(wrong['fk_prediction']).max() > 1.0
    finally:
        robot.close()


def test_short_run_bounds(short_run):
    """Stable across seeds: exact truth, a tracking floor, ours bounded, better than the paper."""
    records = short_run['records']
    summary = {name: accuracy.summarise(records, name)
               for name in accuracy.LEARNED + accuracy.REFERENCES}
    truth = summary['truth']['all']
    assert summary['truth']['frames'] == sum('tracking' in r for r in records) > 100
    assert truth['translation_mae_mm'].max() < 1e-6
    assert truth['table_I_all_targets_px'].max() < 1e-6
    # The tracker's floor: exact parameters, tracked states.
    oracle = summary['oracle']['all']
    assert oracle['table_I_all_targets_px'].max() < 0.15
    assert oracle['translation_error_over_motion_median'] < 0.05
    tracking = accuracy.tracking_summary(records)
    assert tracking['mae_px'].max() < 0.1
    ours = summary['ours']
    assert ours['frames'] > 20
    assert ours['all']['translation_error_over_motion_median'] < 0.5
    assert ours['all']['orientation_error_norm_median_deg'] < 3.0
    assert ours['all']['table_I_all_targets_px'].max() < 1.5
    assert ours['all']['table_I_all_targets_px'].min() > oracle['table_I_all_targets_px'].min()
    paper = summary['paper']
    assert paper['frames'] > 0
    assert (paper['all']['table_I_all_targets_px'].mean()
            > 2.0 * ours['all']['table_I_all_targets_px'].mean())


def test_reports_and_figures(short_run, tmp_path):
    """The command's outputs: JSON with the paper's values beside ours, both PNGs."""
    euclidean, image = accuracy.finish([short_run], 40, 10.0, 0.0, str(tmp_path))
    for name in ('euclidean_error', 'image_error'):
        assert os.path.getsize(tmp_path / (name + '.png')) > 10000
        with open(tmp_path / (name + '.json')) as stream:
            written = json.load(stream)
        assert written['seeds'] == [SEED]
    with open(tmp_path / 'image_error.json') as stream:
        written = json.load(stream)
    assert written['paper_table_I_px'] == list(accuracy.PAPER_TABLE_I)
    ours = written['summary']['ours']['all']['table_I_all_targets_px']
    assert ours['median'] == ours['min'] == ours['max']    # one seed
    assert np.allclose(ours['median'], accuracy.summarise(short_run['records'], 'ours')['all'][
        'table_I_all_targets_px'])
    assert written['goal_met_all'] == bool(np.all(np.array(ours['median']) <= accuracy.GOAL_PX))
    assert euclidean['summary']['truth']['all']['translation_mae_mm']['max'].max() < 1e-6
