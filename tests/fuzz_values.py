"""Hostile values for the fuzz tests: hypothesis strategies, and the settings every fuzz property runs under.

The values are what a corrupt download, a buggy converter or an attacker could put where a reader expects a
number, a string or a small array: wrong types, wrong shapes, NaN and infinities, integers past int64, strings
with NUL bytes, lone surrogates, path traversal or 100 kB of text, and nested containers of all of them.
"""

from __future__ import annotations

import math

import hypothesis.extra.numpy as hnp
import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

# Suite runs: a few hundred cases per property, the same cases on every run (derandomize), nothing written to
# .hypothesis/ (database=None). benchmarks/fuzz.py runs the same properties with more cases and a random seed.
SUITE_EXAMPLES = 200


def fuzz_settings(max_examples: int = SUITE_EXAMPLES, derandomize: bool = True) -> settings:
    return settings(max_examples=max_examples, derandomize=derandomize, database=None, deadline=None,
                    print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much, HealthCheck.large_base_example])


EDGE_INTS = (0, -1, 1, 7, 2**31, -(2**31) - 1, 2**53 + 1, 2**62, 2**63 - 1, 2**63, -(2**63) - 1, 2**64, 10**30,
             -(10**400))
EDGE_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e308, 1e200, 5e-324, -0.0, 1e-300)
TRAVERSALS = ("../../../../etc/hostname", "/etc/hostname", "..", "../x.jpg", "log/../../x.jpg", "log/CAM_F0/../../../x",
              "//etc/hostname", "./../x", "/", "log/CAM_F0/..", "~/x.jpg", "~root/x")
EDGE_TEXT = ("", " ", ".", "\x00", "a\x00b", "\ud800", "x\udcff.jpg", "\n", "\r\n", "é", "\u202e", "CAM_F0",
             "x" * 300, "y" * 5000, "z" * 100_000, "a/" * 200 + "b", *TRAVERSALS)

# every character, lone surrogates included (hypothesis leaves them out unless told)
ANY_CHAR = st.characters(exclude_categories=())


def _texts(max_size: int) -> st.SearchStrategy[str]:
    return st.one_of(st.sampled_from(EDGE_TEXT), st.text(ANY_CHAR, max_size=max_size))


_DTYPES = (np.float64, np.float32, np.float16, np.int64, np.int8, np.uint64, np.bool_, np.complex128, "<U3", "S2",
           "M8[s]")

# Built once: hypothesis validates a strategy the first time it draws from it, which costs more than the draw.
TEXTS = _texts(24)
SHORT_TEXTS = _texts(8)
INTS = st.one_of(st.sampled_from(EDGE_INTS), st.integers(), st.integers(-3, 20))
FLOATS = st.one_of(st.sampled_from(EDGE_FLOATS), st.floats())
SMALL_ARRAYS = hnp.arrays(dtype=st.sampled_from(_DTYPES).map(np.dtype),
                          shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))
LEAVES = st.one_of(st.none(), st.booleans(), INTS, FLOATS, TEXTS, st.binary(max_size=16), SMALL_ARRAYS,
                   st.sampled_from([np.float64(math.nan), np.int64(-1), np.uint64(2**64 - 1), np.bool_(True),
                                    np.str_("x"), np.float32(math.inf)]))


def _nested(leaves: st.SearchStrategy, max_leaves: int) -> st.SearchStrategy:
    return st.recursive(
        leaves,
        lambda children: st.one_of(
            st.lists(children, max_size=5),
            st.tuples(children, children),
            st.dictionaries(st.one_of(SHORT_TEXTS, st.integers(-2, 2)), children, max_size=4),
            st.frozensets(st.integers(-3, 3), max_size=3),
        ),
        max_leaves=max_leaves,
    )


# anything a pickle or a YAML document can hold, nested
VALUES = _nested(LEAVES, 8)
SMALL_VALUES = _nested(LEAVES, 3)
# what a JSON document decodes to: str keys; null, booleans, numbers, strings, lists, objects
JSON_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), INTS, FLOATS, TEXTS),
    lambda children: st.one_of(st.lists(children, max_size=5), st.dictionaries(_texts(12), children, max_size=5)),
    max_leaves=10)
