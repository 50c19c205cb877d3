"""Tile coding (Eqs. 17-18) and the sparse tile store."""

import numpy as np
import pytest

from visuomotor_ros.core import tiles


def test_offsets_spread_over_the_tile_in_every_dimension():
    coder = tiles.TileCoder((32, 32, 32, 32), 32)
    for d in range(4):
        assert len(np.unique(coder.offsets[:, d])) == 32
    assert coder.offsets.min() >= 0.0 and coder.offsets.max() < 32.0


def test_each_tiling_holds_the_state_in_exactly_one_tile():
    rng = np.random.default_rng(0)
    coder = tiles.TileCoder((32, 24, 40, 16), 8)
    states = rng.uniform(0, 640, size=(50, 4))
    c = coder.coordinates(states)
    low = c * coder.widths - coder.offsets
    assert np.all(low <= states[:, None, :]) and np.all(states[:, None, :] < low + coder.widths)
    keys = coder.keys(states)
    tiling, decoded = tiles.TileCoder.decode(keys)
    assert np.array_equal(decoded, c)
    assert np.array_equal(tiling, np.broadcast_to(np.arange(8), keys.shape))


def test_nearby_states_share_tiles_in_proportion_to_their_distance():
    coder = tiles.TileCoder((32, 32, 32, 32), 32)
    s = np.array([[300.0, 200.0, 280.0, 200.0]])
    for shift in (0, 1, 5, 16, 31, 32, 40):
        t = s + np.array([[shift, 0.0, 0.0, 0.0]])
        shared = np.sum(coder.keys(s)[0] == coder.keys(t)[0])
        assert shared == max(32 - shift, 0)


def test_coder_rejects_bad_settings_and_states():
    with pytest.raises(ValueError, match='positive'):
        tiles.TileCoder((32, 0, 32, 32), 4)
    with pytest.raises(ValueError, match='tilings'):
        tiles.TileCoder((32,) * 4, 0)
    coder = tiles.TileCoder()
    with pytest.raises(ValueError, match='NaN'):
        coder.keys(np.array([[np.nan, 1, 2, 3]]))
    with pytest.raises(ValueError, match='range'):
        coder.keys(np.array([[1e9, 1, 2, 3]]))
    with pytest.raises(ValueError, match='shape'):
        coder.keys(np.zeros((2, 3)))


def test_store_acquires_finds_and_evicts_the_least_recently_used():
    store = tiles.TileStore(4)
    slots, created = store.acquire(np.array([10, 11]), tick=1)
    assert len(created) == 2 and len(store) == 2
    assert np.array_equal(store.find(np.array([11, 10, 99])), [slots[1], slots[0], -1])
    store.acquire(np.array([12, 13]), tick=2)
    store.acquire(np.array([10]), tick=3)          # 10 is used again: 11 is now the oldest
    slots, created = store.acquire(np.array([14, 12]), tick=4)
    assert len(created) == 1 and store.evictions == 1
    assert store.find(np.array([11]))[0] == -1
    assert np.all(store.find(np.array([10, 12, 13, 14])) >= 0)
    assert len(store) == 4


def test_store_never_evicts_what_the_request_uses():
    store = tiles.TileStore(3)
    store.acquire(np.array([1, 2, 3]), tick=1)
    slots, created = store.acquire(np.array([1, 2, 4]), tick=2)
    assert store.find(np.array([3]))[0] == -1 and np.all(slots >= 0)
    with pytest.raises(ValueError, match='at most 3'):
        store.acquire(np.array([5, 6, 7, 8]), tick=3)


def test_acquire_leading_takes_the_longest_prefix_the_store_can_hold():
    rng = np.random.default_rng(4)
    store = tiles.TileStore(40)
    cut = 0
    for tick in range(300):
        keys = rng.integers(0, int(rng.integers(5, 200)), size=(int(rng.integers(0, 30)), 4))
        fit, slots, _ = store.acquire_leading(keys, tick)   # never refused
        assert len(np.unique(keys[:fit])) <= 40
        assert fit == len(keys) or len(np.unique(keys[:fit + 1])) > 40
        assert slots.shape == (fit, 4) and np.array_equal(store.find(keys[:fit]), slots)
        cut += fit < len(keys)
    print('requests cut short: %d of 300' % cut)
    assert cut >= 50


def test_store_state_round_trip():
    store = tiles.TileStore(5)
    store.acquire(np.array([7, 8, 9]), tick=4)
    copy = tiles.TileStore(5)
    copy.restore(**store.state())
    assert np.array_equal(copy.find(np.array([7, 8, 9, 1])), store.find(np.array([7, 8, 9, 1])))
    with pytest.raises(ValueError, match='capacity'):
        tiles.TileStore(6).restore(**store.state())


class _DictStore:
    """The store's rules written the plain way (a dict, one key at a time), for comparison."""

    def __init__(self, capacity):
        self.slot_of, self.last_used = {}, np.zeros(capacity, dtype=np.int64)
        self.keys = np.full(capacity, -1, dtype=np.int64)
        self.free = list(range(capacity - 1, -1, -1))
        self.evicting = 0                         # requests that evicted

    def acquire(self, keys, tick):
        unique = sorted(set(keys.tolist()))
        missing = [k for k in unique if k not in self.slot_of]
        created = []
        if len(missing) > len(self.free):
            self.evicting += 1
            age = self.last_used.astype(float)
            age[self.keys < 0] = np.inf
            age[[self.slot_of[k] for k in unique if k in self.slot_of]] = np.inf
            for slot in np.argpartition(age, len(missing) - len(self.free) - 1)[
                    :len(missing) - len(self.free)].tolist():
                del self.slot_of[int(self.keys[slot])]
                self.keys[slot] = -1
                self.free.append(slot)
        for key in missing:
            self.slot_of[key] = self.free.pop()
            self.keys[self.slot_of[key]] = key
            created.append(self.slot_of[key])
        slots = np.array([self.slot_of[k] for k in keys.tolist()], dtype=np.int64)
        self.last_used[slots] = tick
        return slots, np.array(created, dtype=np.int64)


def test_store_matches_the_plain_rules_over_random_requests_with_evictions():
    rng = np.random.default_rng(3)
    store, plain = tiles.TileStore(40), _DictStore(40)
    for tick in range(400):
        keys = rng.integers(0, 120, size=rng.integers(1, 60)) * 7919 + 3
        if len(np.unique(keys)) > 40:
            continue
        slots, created = store.acquire(keys, tick)
        expected, expected_created = plain.acquire(keys, tick)
        assert np.array_equal(slots, expected) and np.array_equal(created, expected_created)
        probe = rng.integers(0, 120, size=30) * 7919 + 3
        assert np.array_equal(store.find(probe),
                              [plain.slot_of.get(k, -1) for k in probe.tolist()])
        if tick % 97 == 0:                        # a checkpoint round trip on the way
            copy = tiles.TileStore(40)
            copy.restore(**store.state())
            store = copy
    assert len(store) == len(plain.slot_of)
    print('requests that evicted: %d of 400' % plain.evicting)
    assert plain.evicting > 200


def test_tile_average_is_eq_18_over_active_tiles():
    values = np.arange(12.0).reshape(4, 3)
    mean, count = tiles.tile_average(values, np.array([True, False, True, False]))
    assert count == 2 and np.allclose(mean, (values[0] + values[2]) / 2)
    mean, count = tiles.tile_average(values, np.zeros(4, dtype=bool))
    assert count == 0 and np.isnan(mean).all()
    mean, _ = tiles.tile_average(values, np.ones(4, dtype=bool), weights=np.array([1, 0, 0, 3]))
    assert np.allclose(mean, (values[0] + 3 * values[3]) / 4)


@pytest.mark.parametrize('tilings', range(1, 65))
def test_offsets_are_distinct_along_every_axis(tilings):
    coder = tiles.TileCoder((32.0, 24.0, 40.0, 16.0), tilings)
    for d in range(4):
        assert len(np.unique(coder.offsets[:, d])) == tilings, 'axis %d' % d
    assert np.all((coder.offsets >= 0.0) & (coder.offsets < coder.widths))
    if np.gcd(tilings, 105) == 1:   # the paper's 32 and every N coprime to 3, 5, 7: unchanged
        assert tiles.displacements(tilings).tolist() == [1, 3, 5, 7]
