"""scripts/bench_latency.py --hops: a pass split into its segments from the nodes' traces."""

import importlib.util
import os

import numpy as np

SCRIPT = os.path.join(os.path.dirname(__file__), '..', 'scripts', 'bench_latency.py')


def load_script():
    spec = importlib.util.spec_from_file_location('bench_latency_script', SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def synthetic_traces(rng, passes, gap=0.3):
    """Return (passes, learner events, servo events, true segments) of seeded passes.

    Each pass has the events traced_node records, at random segment lengths;
    between passes the learner has a callback with no answer (a frame that
    waited for its pose), which no pass may take.
    """
    probe, learner, servo, truth = [], [], [], []
    t = 10.0
    for _ in range(passes):
        lengths = rng.uniform(0.1e-3, 3e-3, size=8)
        marks = t + np.concatenate([[0.0], np.cumsum(lengths)])
        sent, taken, answer, answered, parameters, decision, goal, goal_end, received = marks
        learner += [('callback', taken, answered + 1e-5), ('publish', answer, answered)]
        servo += [('callback', parameters, goal_end + 1e-5), ('step', decision, goal_end),
                  ('publish', goal, goal_end)]
        probe.append((sent, received))
        truth.append(lengths * 1e3)
        learner.append(('callback', received + 0.1, received + 0.1002))   # no answer
        t = received + gap
    order = rng.permutation(len(learner))          # the traces need not be in order
    return probe, [learner[i] for i in order], servo, np.array(truth)


def test_hop_segments_split_every_pass_into_its_eight_segments():
    bench = load_script()
    rng = np.random.default_rng(5)
    passes, learner, servo, truth = synthetic_traces(rng, 40)
    segments = bench.hop_segments(passes, learner, servo)
    assert segments.shape == (40, len(bench.HOPS)) == truth.shape
    np.testing.assert_allclose(segments, truth, rtol=1e-6, atol=1e-9)
    totals = [(received - sent) * 1e3 for sent, received in passes]
    np.testing.assert_allclose(segments.sum(axis=1), totals, rtol=1e-9)


def test_a_pass_missing_an_event_is_left_out_not_mixed_with_the_next():
    bench = load_script()
    rng = np.random.default_rng(6)
    passes, learner, servo, truth = synthetic_traces(rng, 10)
    goals = [k for k, event in enumerate(servo) if event[0] == 'publish']
    del servo[goals[3]]                            # pass 3's goal publish is missing
    segments = bench.hop_segments(passes, learner, servo)
    kept = [k for k in range(10) if k != 3]
    assert len(segments) == 9
    np.testing.assert_allclose(segments, truth[kept], rtol=1e-6, atol=1e-9)
    assert len(bench.hop_segments(passes, [], servo)) == 0
