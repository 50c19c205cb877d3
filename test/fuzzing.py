"""Shared pieces of the property tests: counting the inputs that reach the property assert.

A property test whose inputs all fail validation checks nothing but the
validation. Each property test counts its generated inputs and those that got
past validation to its property assert (:class:`Reach`), prints both and
asserts that at least :data:`MINIMUM` of them did. Inputs are generated
mostly well-shaped with bad or extreme values (:func:`mostly`), plus a share
of wrong shapes and types.
"""

from hypothesis import strategies as st

#: Share of the generated inputs that must reach a property assert.
MINIMUM = 0.5


class Reach:
    """Counts generated inputs and those reaching the property assert of one test.

    Call :meth:`generated` at the top of the property, :meth:`reached` just
    before its assert, :meth:`check` after hypothesis ran it.
    """

    def __init__(self, name):
        self.name, self.inputs, self.hits = name, 0, 0

    def generated(self):
        """Count one generated input."""
        self.inputs += 1

    def reached(self):
        """Count one input that reached the property assert."""
        self.hits += 1

    def report(self, minimum=MINIMUM):
        """Print the count; return the share of the inputs that reached the property."""
        share = self.hits / max(self.inputs, 1)
        print('\n%s: %d of %d generated inputs reached the property assert (%.0f %%; at least '
              '%.0f %% must)' % (self.name, self.hits, self.inputs, 100 * share,
                                 100 * minimum))
        return share

    def check(self, minimum=MINIMUM):
        """Print the count; assert at least ``minimum`` of the inputs reached the property."""
        share = self.report(minimum)
        assert self.inputs > 0 and share >= minimum, (self.name, self.hits, self.inputs)
        return share


def mostly(valid, invalid, tenths=8):
    """Return a strategy drawing from ``valid`` ``tenths`` times in ten, else from ``invalid``."""
    return st.sampled_from([True] * tenths + [False] * (10 - tenths)).flatmap(
        lambda ok: valid if ok else invalid)


def check_all(counters, minimum=MINIMUM):
    """Print every counter of ``counters`` that ran, then assert each reached ``minimum``."""
    ran = [c for c in counters if c.inputs]
    short = [(c.name, c.hits, c.inputs) for c in ran if c.report(minimum) < minimum]
    assert not short, 'below %.0f %%: %s' % (100 * minimum, short)
    return sum(c.inputs for c in ran)


def parameter_values(params_class, name, wild):
    """Values for parameter ``name`` of a node's parameter dataclass: mostly of its type and range.

    Valid values as its spec describes them (choices, range, tuples near the
    default), else ``wild`` (any type, out of range) two times in ten.
    """
    item = params_class.__dataclass_fields__[name]
    default = item.default
    spec = item.metadata['param']     # made by nodes.common.param
    low, high, choices = spec.low, spec.high, spec.choices
    if choices is not None:
        valid = st.sampled_from(choices)
    elif isinstance(default, bool):
        valid = st.booleans()
    elif isinstance(default, tuple):
        valid = st.lists(st.floats(-0.05, 0.05), min_size=len(default),
                         max_size=len(default)).map(
            lambda noise: [float(d) + n for d, n in zip(default, noise)])
    elif isinstance(default, int) and low is not None:
        valid = st.integers(low, high)
    elif isinstance(default, float) and low is not None:
        valid = st.floats(low, high)
    elif isinstance(default, str):
        valid = st.text(max_size=6)
    else:
        valid = st.just(default)
    return mostly(valid, wild)
