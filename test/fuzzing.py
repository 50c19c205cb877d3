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

    def check(self, minimum=MINIMUM):
        """Print the count; assert at least ``minimum`` of the inputs reached the property."""
        share = self.hits / max(self.inputs, 1)
        print('\n%s: %d of %d generated inputs reached the property assert (%.0f %%; at least '
              '%.0f %% must)' % (self.name, self.hits, self.inputs, 100 * share,
                                 100 * minimum))
        assert self.inputs > 0 and share >= minimum, (self.name, self.hits, self.inputs)
        return share


def mostly(valid, invalid, tenths=8):
    """Return a strategy drawing from ``valid`` ``tenths`` times in ten, else from ``invalid``."""
    return st.sampled_from([True] * tenths + [False] * (10 - tenths)).flatmap(
        lambda ok: valid if ok else invalid)
