"""scripts/bench_latency.py: the passes' two alternating sets; --hops' segments from traces."""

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


class SwitchedProbe:
    """What :func:`alternate` uses of the probe: ``watch_parameters``, each call recorded."""

    def __init__(self):
        self.watched = False
        self.calls = []

    def watch_parameters(self, on):
        self.watched = on
        self.calls.append(on)


def test_alternate_makes_both_sets_in_alternating_blocks_after_a_warmup_it_drops():
    bench = load_script(SCRIPT, 'bench_latency_script')
    probe, states, rng = SwitchedProbe(), [], np.random.default_rng(7)

    def one_pass():                     # records the probe's state; a fifth of the passes fail
        states.append(probe.watched)
        return None if rng.random() < 0.2 else (len(states) - 1, probe.watched)

    off, on = bench.alternate(probe, 23, one_pass)
    warmup = bench.WARMUP
    print('%d passes for 2 x 23 kept, %d dropped as warm-up' % (len(states), warmup))
    assert len(off) == len(on) == 23
    assert [w for _, w in off] == [False] * 23 and [w for _, w in on] == [True] * 23
    assert states[:warmup] == [False] * warmup
    assert min(k for k, _ in off + on) >= warmup           # no warm-up pass is kept
    assert sum(a != b for a, b in zip(states[warmup:], states[warmup + 1:])) \
        == 2 * bench.BLOCKS - 1                            # off, on, off, on, ...
    blocks = [list(g) for g in np.split(np.array(states[warmup:]), np.flatnonzero(
        np.diff(np.array(states[warmup:], dtype=int))) + 1)]
    assert len(blocks) == 2 * bench.BLOCKS
    assert not probe.watched and probe.calls[-1] is False   # off PARAMETERS on return


def test_alternate_gives_up_on_a_block_after_four_times_its_size():
    bench = load_script(SCRIPT, 'bench_latency_script')
    probe, count = SwitchedProbe(), []

    def no_goal():
        count.append(1)

    off, on = bench.alternate(probe, 10, no_goal)
    size = -(-10 // bench.BLOCKS)
    assert off == [] and on == []
    assert len(count) == bench.WARMUP + bench.BLOCKS * 2 * 4 * size
