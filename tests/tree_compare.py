"""Comparing two pytrees of arrays leaf by leaf, exactly or to a stated tolerance.

The rule the suite follows: bit-equality only where the same compiled program runs twice
(a resume, a round trip through a file, data that is only moved), or where every operation
is exact (integers, booleans, keys, counts). Where two different programs compute the same
function (a fused and a split chunk, a vmapped and a single pass, the evaluation inside the
rollout and on its own), XLA fuses and vectorises them differently and the float rounding
differs in the last place on some instruction sets and not on others: those compare their
float leaves to a tolerance, with the reason stated where they are called.
"""

from __future__ import annotations

import jax
import numpy as np


def _is_exact_kind(array: np.ndarray) -> bool:
    return not np.issubdtype(array.dtype, np.floating) and not np.issubdtype(array.dtype, np.complexfloating)


def _raw(leaf) -> np.ndarray:
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(leaf))
    return np.asarray(leaf)


def assert_trees_equal(actual, expected) -> None:
    """The same tree structure and every leaf bit for bit (the same program run twice)."""
    leaves_a, tree_a = jax.tree_util.tree_flatten_with_path(actual)
    leaves_b, tree_b = jax.tree_util.tree_flatten_with_path(expected)
    assert tree_a == tree_b
    for (path, a), (_, b) in zip(leaves_a, leaves_b):
        np.testing.assert_array_equal(_raw(a), _raw(b), err_msg=jax.tree_util.keystr(path))


def assert_trees_close(actual, expected, *, rtol: float, atol: float, why: str) -> None:
    """The same tree structure; integer, boolean and key leaves bit for bit, float leaves
    within atol + rtol·|expected| (NaN where the other is NaN). `why` says why the two sides
    are different programs; it is part of the failure message."""
    leaves_a, tree_a = jax.tree_util.tree_flatten_with_path(actual)
    leaves_b, tree_b = jax.tree_util.tree_flatten_with_path(expected)
    assert tree_a == tree_b
    for (path, a), (_, b) in zip(leaves_a, leaves_b):
        a, b, name = _raw(a), _raw(b), jax.tree_util.keystr(path)
        assert a.shape == b.shape and a.dtype == b.dtype, (name, a.shape, b.shape, a.dtype, b.dtype)
        if _is_exact_kind(a):
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=f"{name} ({why})")


def assert_rows_close(got: list[dict], expected: list[dict], *, rtol: float, atol: float, why: str) -> None:
    """metrics.jsonl rows of two runs, row for row: the same keys, integers, strings and
    None exactly, floats within atol + rtol·|expected|. `why` says why they are two programs."""
    assert len(got) == len(expected), (len(got), len(expected))
    for a, b in zip(got, expected):
        assert a.keys() == b.keys(), (sorted(a.keys() ^ b.keys()), a, b)
        for key in a:
            x, y = a[key], b[key]
            if isinstance(x, float) and isinstance(y, float):
                close = (np.isnan(x) and np.isnan(y)) or abs(x - y) <= atol + rtol * abs(y)
                assert close, (key, x, y, why, a)
            else:
                assert x == y, (key, x, y, a)
