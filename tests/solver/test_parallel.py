"""Solves on several threads (solver/parallel.py) give exactly the results of one thread:
the tracker's candidate starts, the global fit's per-frame passes."""

import threading

import numpy as np
import pytest

from metaball_mocap.bench.track_bench import observations, walk
from metaball_mocap.solver import body, fit, parallel, track


@pytest.fixture()
def threads():
    """Run a test's body with a given thread count, then restore the default."""
    yield parallel.set_threads
    parallel.set_threads(None)


def test_map_ordered_keeps_the_order_uses_threads_and_raises_the_first_error(threads):
    threads(2)
    seen = set()

    def work(k):
        seen.add(threading.get_ident())
        return k * k

    assert parallel.map_ordered(work, range(40)) == [k * k for k in range(40)]
    assert len(seen) >= 1 and threading.get_ident() not in seen  # the calls ran in the pool

    def fail(k):
        if k in (5, 7):
            raise ValueError(f"item {k}")
        return k

    with pytest.raises(ValueError, match="item 5"):
        parallel.map_ordered(fail, range(10))
    threads(1)
    assert parallel.threads() == 1
    seen.clear()
    parallel.map_ordered(work, range(3))
    assert seen == {threading.get_ident()}  # one thread: the caller's


def test_tracking_and_the_global_fit_are_the_same_on_one_and_on_two_threads(threads):
    model = body.default_body("tracking")
    truth = walk(model, 5)
    frames = observations(model, truth, np.random.default_rng(3), 1200)
    runs = {}
    for n in (1, 2):
        threads(n)
        runs[n] = track.track(model, list(enumerate(frames)), truth[0])
    assert [r.start for r in runs[1]] == [r.start for r in runs[2]]
    assert any(r.start == "predicted" for r in runs[1]) or len(runs[1]) > 2  # both starts were solved
    for a, b in zip(runs[1], runs[2], strict=True):
        np.testing.assert_array_equal(a.state, b.state)
    shape = body.default_body("shape")
    starts = [fit.transfer_state(model, shape, r.state) for r in runs[1]]
    fits = {}
    for n in (1, 2):
        threads(n)
        fits[n] = fit.fit_sequence(shape, frames, starts, fit.FitOptions(max_iterations=3))
    assert fits[1].cost < fits[1].initial_cost  # the fit did something
    assert fits[1].cost == fits[2].cost
    for a, b in zip(fits[1].states, fits[2].states, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_thread_count_comes_from_the_environment_and_a_bad_value_is_warned_about(threads, monkeypatch):
    monkeypatch.setenv(parallel.ENV, "3")
    assert parallel.threads() == 3
    threads(1)
    assert parallel.threads() == 1  # set_threads wins
    threads(None)
    monkeypatch.setenv(parallel.ENV, "many")
    with pytest.warns(UserWarning, match="many"):
        assert parallel.threads() >= 1
