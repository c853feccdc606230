"""Damage for JSON inputs, shared by the property tests of every JSON a user hands us
(tests/test_faults.py: dataset.json; tests/test_web_package.py: a web package's manifest)."""

from __future__ import annotations

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

#: property tests run in CI: few, fixed examples (every run tries the same ones)
PROPERTY = settings(max_examples=12, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])
#: what a damaged or hostile JSON file may hold in place of a value
JUNK = st.sampled_from([None, True, -1, 0, 0.5, 1e30, -1e300, float("nan"), float("inf"), "",
                        "x", "../outside.png", "/etc/passwd", [], {}, [1, 2], [[0] * 4] * 4])


def mutate(data, node):
    """Replace or delete one value somewhere in the JSON tree ``node`` (in place), most often
    deep inside it (a frame's camera, a path), where the checks are least obvious."""
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = keys[data.draw(st.integers(0, len(keys) - 1), label="key")]
        child = node[key]
        if not (isinstance(child, (dict, list)) and child) or \
                data.draw(st.integers(0, 3), label="stop here") == 3:
            break
        node = child
    if isinstance(node, dict) and data.draw(st.booleans(), label="delete"):
        del node[key]
    else:
        node[key] = data.draw(JUNK, label="value")
