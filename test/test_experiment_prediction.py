"""The prediction experiment in short: held-out states, scoring, and the arms' ordering.

The short run (seed 0, 200 frames, 40 held-out states, the rig arm only: the
tile arms have no prediction at almost any held-out state that early, and
the hybrid's 32 tilings make it slow, which the full run reports) checks
what the full experiment reports: the rig model predicts true motions at
states the exploration never started from through its own lens family (the
pinhole world is its special case). The threshold sits at the value
measured on seed 0 plus the margin stated beside it.
"""

import numpy as np
import pytest

from visuomotor_ros.experiments import arms, convergence, prediction
from visuomotor_ros.experiments.harness import SimulatedRobot


class _Half:
    """A stand-in learner: exact on the first half of the tests, none on the rest."""

    def __init__(self, tests):
        self.known = {tuple(s): after for s, _, after in tests[:len(tests) // 2]}

    def predict(self, state, H):
        if tuple(state) not in self.known:
            raise ValueError('no parameters')
        return self.known[tuple(state)] + 0.5


def test_held_out_states_are_not_the_ready_pose_and_score_counts_coverage():
    robot = SimulatedRobot(seed=5)
    try:
        tests = prediction.held_out_states(robot, 20, np.random.default_rng(5))
        home = np.array([robot.true_state(t, robot.home) for t in convergence.TARGETS])
    finally:
        robot.close()
    assert len(tests) == 20
    for state, H, after in tests:
        # Never a state of the ready pose, and a real motion to predict.
        assert np.abs(home - state).max(axis=1).min() > 1.0
        assert np.abs(after - state).max() > 0.5
        assert np.allclose(H[3], [0, 0, 0, 1])
    figures = prediction.score(_Half(tests), tests)
    assert figures['coverage'] == 0.5 and figures['states'] == 20
    assert figures['mae_px'] == pytest.approx(0.5)


def test_unknown_world_and_arm_are_refused():
    with pytest.raises(ValueError):
        prediction.world_options('fisheye')
    with pytest.raises(ValueError):
        arms.check_arms(['tiles', 'oracle'])
    assert prediction.world_options('pinhole') == {'distortion': 'pinhole'}


#: Measured on seed 0 after 200 frames in the rig model's own lens family (40 held-out
#: states): 0.019 px (0.054 px after 100 frames); the bound leaves 0.021 px of margin and
#: stays below the goal of issue 10 at 300 frames (0.05 px).
MODEL_FAMILY_MAE_PX = 0.04


def test_rig_arm_predicts_held_out_states_through_its_lens_family():
    """Seed 0, 200 frames, 40 held-out states, distortion k1 = -0.25, k2 = 0.05, p = 0.001."""
    report = prediction.run_world(0, 'model_family', ('rig',), frames=(100, 200), states=40)
    rig = report['rig']
    print('\nrig, model_family, seed 0: %s' % {k: v for k, v in rig.items()
                                               if k.startswith('frames_')})
    assert rig['frames_200']['coverage'] == 1.0
    assert rig['frames_200']['mae_px'] <= MODEL_FAMILY_MAE_PX
