"""scripts/bench_latency.py --hops: a pass split into its segments from the nodes' traces."""

import os

import numpy as np

from conftest import load_script

SCRIPT = os.path.join(os.path.dirname(__file__), '..', 'scripts', 'bench_latency.py')


def synthetic_traces(rng, passes, gap=0.3):
    """Return (passes, learner events, servo events, true rows) of seeded passes.

    Each pass has the events traced_node records, at random lengths: six
    segments, and publish calls that end before or after the reader has
    started (the reader may start within the call). Between passes the
    learner has a callback with no answer (a frame that waited for its
    pose), which no pass may take. True rows: the six segments, then the two
    publish calls (ms).
    """
    probe, learner, servo, truth = [], [], [], []
    t = 10.0
    for _ in range(passes):
        lengths = rng.uniform(0.1e-3, 3e-3, size=6)
        sent, taken, answer, parameters, decision, goal, received = t + np.concatenate(
            [[0.0], np.cumsum(lengths)])
        calls = rng.uniform(0.2, 1.5, size=2) * lengths[[2, 5]]   # < or > the delivery
        learner += [('callback', taken, answer + calls[0] + 1e-5),
                    ('publish', answer, answer + calls[0])]
        servo += [('callback', parameters, goal + calls[1] + 1e-5),
                  ('step', decision, goal + calls[1]), ('publish', goal, goal + calls[1])]
        probe.append((sent, received))
        truth.append(np.concatenate([lengths, calls]) * 1e3)
        learner.append(('callback', received + 0.1, received + 0.1002))   # no answer
        t = received + gap
    order = rng.permutation(len(learner))          # the traces need not be in order
    return probe, [learner[i] for i in order], servo, np.array(truth)


def test_hop_segments_split_every_pass_into_its_six_segments_and_two_calls():
    bench = load_script(SCRIPT, 'bench_latency_script')
    rng = np.random.default_rng(5)
    passes, learner, servo, truth = synthetic_traces(rng, 40)
    segments = bench.hop_segments(passes, learner, servo)
    assert segments.shape == (40, len(bench.HOPS) + len(bench.CALLS)) == truth.shape == (40, 8)
    np.testing.assert_allclose(segments, truth, rtol=1e-6, atol=1e-9)
    totals = [(received - sent) * 1e3 for sent, received in passes]
    np.testing.assert_allclose(segments[:, :len(bench.HOPS)].sum(axis=1), totals, rtol=1e-9)
    within = segments[:, 6] > segments[:, 2]       # the servo started within the publish call
    print('passes whose reader started within the publish call: %d of 40' % within.sum())
    assert 5 <= within.sum() <= 35


def test_a_pass_missing_an_event_is_left_out_not_mixed_with_the_next():
    bench = load_script(SCRIPT, 'bench_latency_script')
    rng = np.random.default_rng(6)
    passes, learner, servo, truth = synthetic_traces(rng, 10)
    goals = [k for k, event in enumerate(servo) if event[0] == 'publish']
    del servo[goals[3]]                            # pass 3's goal publish is missing
    segments = bench.hop_segments(passes, learner, servo)
    kept = [k for k in range(10) if k != 3]
    assert len(segments) == 9
    np.testing.assert_allclose(segments, truth[kept], rtol=1e-6, atol=1e-9)
    assert len(bench.hop_segments(passes, [], servo)) == 0
