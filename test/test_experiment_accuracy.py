"""Experiments 3 and 4 (Fig. 7, Fig. 8, Table I): the protocol, a short run, the reports.

The short run (one seed, 40 motions, ~140 frames, the rig arms only: the
tile arms at the paper's 32 px x 32 tilings have no parameters for the four
initial states that early, which the full run reports) checks what holds for
any seed: the protocol's ground truth is exact, the tracker sets a floor,
the hybrid's Table I and true-motion prediction are bounded near it and the
estimated translation error is a small fraction of the motion. The
thresholds are the values measured on this seed plus the margins stated
beside them; the converged figures come from the full command (README).
"""

import json
import os

import numpy as np
import pytest

from visuomotor_ros.core import geometry
from visuomotor_ros.experiments import accuracy
from visuomotor_ros.experiments.harness import SimulatedRobot

SEED = 4
SHORT_ARMS = ('rig', 'hybrid')
#: Measured on seed 4 (rig / hybrid): 132 frames with an estimate; |t^ - t| / |t| 0.017 /
#: 0.018; Table I (4 targets) at most 0.052 px per coordinate; settled true-motion
#: prediction at most 0.060 / 0.065 px (the oracle's floor: 0.060 px). Margins: 32 frames,
#: a factor 2, the goal of issue 10 (0.1 px), a factor ~1.8.
HYBRID_FRAMES = 100
HYBRID_TRANSLATION_RATIO = 0.04
HYBRID_TABLE_I_PX = 0.1
HYBRID_FK_PX = 0.12


@pytest.fixture(scope='module')
def short_run():
    return accuracy.run_seed(SEED, 40, progress=False, arms=SHORT_ARMS)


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
    for name in SHORT_ARMS:
        arm = summary[name]
        assert arm['frames'] > HYBRID_FRAMES, (name, arm['frames'])
        assert arm['all']['translation_error_over_motion_median'] < HYBRID_TRANSLATION_RATIO
        assert arm['all']['table_I_all_targets_px'].max() < HYBRID_TABLE_I_PX, name
        assert arm['settled']['fk_prediction_mae_px'].max() < HYBRID_FK_PX, name
    for name in ('paper', 'tiles'):
        assert summary[name]['frames'] == 0, 'not run in the short version'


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
    assert written['summary']['ours'] == written['summary']['hybrid'], 'ours is the default arm'
    assert ours['median'] == ours['min'] == ours['max']    # one seed
    assert np.allclose(ours['median'], accuracy.summarise(short_run['records'], 'hybrid')[
        'all']['table_I_all_targets_px'])
    assert written['goal_met_all'] == bool(np.all(np.array(ours['median']) <= accuracy.GOAL_PX))
    assert os.path.getsize(tmp_path / 'true_motion_prediction.png') > 10000
    assert euclidean['summary']['truth']['all']['translation_mae_mm']['max'].max() < 1e-6
