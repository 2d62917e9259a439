"""The synchroniser in isolation: message_filters' ApproximateTime behaviour on the sequences of
message_filters' own test suite (test_approximate_time_policy.cpp, cases rewritten here from their
timelines), its max-interval bound, no message reused, drop accounting; exact sync as before."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stereowide_ros.camera.sync import (
    ApproximateTimeSync,
    PairSynchronizer,
    StampCache,
    SyncConfig,
)

S = 10**9  # the cases' time unit: one second


def run(events, queue_size, n=2, **kw):
    """Feed (time in s, topic) events; returns the emitted sets as tuples of stamps in s."""
    sync = ApproximateTimeSync(n, queue_size, **kw)
    out = []
    for t, topic in events:
        for s in sync.add(topic, int(t * S), f"{'abcd'[topic]}{t}"):
            out.append(tuple(stamp / S for stamp, _ in s))
    return out, sync


# name -> (events as (time, topic), expected sets, queue size); timelines as in message_filters
CASES = {
    # A: a..b..c   B: A..B..C  ->  every exact pair, as soon as complete
    "exact match": (
        [(0, 0), (0, 1), (3, 0), (3, 1), (6, 0), (6, 1)],
        [(0, 0), (3, 3), (6, 6)],
        10,
    ),
    # A: a..b..c.  B: .A..B..C  ->  (a,A) (b,B); (c,C) waits for a later message
    "perfect match": ([(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1)], [(0, 1), (3, 4)], 10),
    # A: a.xb..c.  B: .A...B.C  ->  (a,A) (c,B)
    "imperfect match": (
        [(0, 0), (1, 1), (2, 0), (3, 0), (5, 1), (6, 0), (7, 1)],
        [(0, 1), (6, 5)],
        10,
    ),
    # A: a...........b....c.  B: .......A.......B..C  ->  (b,A) (c,C)
    "acceleration": (
        [(0, 0), (7, 1), (12, 0), (15, 1), (17, 0), (18, 1)],
        [(12, 7), (17, 18)],
        10,
    ),
    # queue 1 is too small: A: a...b...c.d..e.  B: .A.B...C...D..E  ->  (b,B) (d,D)
    "dropped messages, queue 1": (
        [(0, 0), (1, 1), (3, 1), (4, 0), (7, 1), (8, 0), (10, 0), (11, 1), (13, 0), (14, 1)],
        [(4, 3), (10, 11)],
        1,
    ),
    # queue 2 is just enough: (a,A) (b,B) (c,C) (d,D)
    "dropped messages, queue 2": (
        [(0, 0), (1, 1), (3, 1), (4, 0), (7, 1), (8, 0), (10, 0), (11, 1), (13, 0), (14, 1)],
        [(0, 1), (4, 3), (8, 7), (10, 11)],
        2,
    ),
    # queue 5: A: abcdefghiklmnp.  B: ...j......o....  (j at 3 arrives late) ->  (l,o) only
    "long queue": (
        [(t, 0) for t in range(9)]
        + [(3, 1)]
        + [(t, 0) for t in (9, 10, 11, 12)]
        + [(10, 1), (13, 0)],
        [(10, 10)],
        5,
    ),
    # A: a..b  B: .A.B  ->  B then b: (a,A) and (b,B) out of one add
    "double publish": ([(0, 0), (1, 1), (3, 1), (3, 0)], [(0, 1), (3, 3)], 10),
}


@pytest.mark.parametrize("name", list(CASES))
def test_message_filters_cases(name):
    events, want, qs = CASES[name]
    got, sync = run(events, qs)
    assert got == want
    assert sync.added == sync.n * sync.emitted + sync.dropped + sum(sync.held())


def test_double_publish_is_one_add():
    sync = ApproximateTimeSync(2, 10)
    assert (
        sync.add(0, 0, "a") == []
        and sync.add(1, 1 * S, "A") == []
        and sync.add(1, 3 * S, "B") == []
    )
    assert [tuple(i for _, i in s) for s in sync.add(0, 3 * S, "b")] == [("a", "A"), ("b", "B")]


def test_four_topics_and_early_publish():
    """message_filters' FourTopics and EarlyPublish cases: the policy is not specific to pairs."""
    ev = [
        (0, 0),
        (1, 1),
        (2, 2),
        (3, 3),
        (5, 0),
        (5, 3),
        (6, 1),
        (6, 2),
        (8, 0),
        (9, 1),
        (10, 2),
        (11, 3),
        (10, 0),
        (13, 0),
        (14, 1),
    ]
    assert run(ev, 10, n=4)[0] == [(0, 1, 2, 3), (5, 6, 6, 5), (10, 9, 10, 11)]
    assert run([(0, 0), (1, 1), (2, 2), (3, 3), (7, 0)], 10, n=4)[0] == [(0, 1, 2, 3)]


def test_rate_bound():
    """message_filters' RateBound case: a known minimum period on topic A proves optimality
    sooner."""
    ev = [(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1)]
    assert run(ev, 10, lower_bounds_ns=[int(1.5 * S), 0])[0] == [(0, 1), (3, 4)]
    assert run(ev, 10, lower_bounds_ns=[2 * S, 0])[0] == [(0, 1), (3, 4), (6, 7)]


def test_max_interval_bound():
    """setMaxIntervalDuration: no set wider than the bound, even the best one available."""
    ev = [(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1), (9, 0)]
    assert run(ev, 10)[0] == [(0, 1), (3, 4), (6, 7)]
    assert run(ev, 10, max_interval_ns=S)[0] == [(0, 1), (3, 4), (6, 7)]  # 1 s wide: allowed
    assert run(ev, 10, max_interval_ns=S - 1)[0] == []  # 1 ns narrower: none
    # far apart streams never pair; a later exact pair still does
    got, sync = run(
        [(0, 0), (0.5, 1), (1, 0), (1.5, 1), (2, 0), (2, 1), (3, 0)], 10, max_interval_ns=S // 10
    )
    assert got == [(2, 2)] and sync.dropped == 4


def test_flush_emits_the_pending_best_pair():
    sync = ApproximateTimeSync(2, 10)
    assert sync.add(0, 0, "a") == [] and sync.add(1, S, "A") == []  # best so far, not yet provable
    assert [tuple(i for _, i in s) for s in sync.flush()] == [("a", "A")]
    assert sync.flush() == [] and sync.held() == [0, 0]


@settings(max_examples=300, deadline=None)
@given(
    events=st.lists(st.tuples(st.integers(0, 40), st.integers(0, 1)), max_size=60),
    qs=st.integers(1, 6),
    bound=st.one_of(st.none(), st.integers(0, 5)),
)
def test_properties_on_random_streams(events, qs, bound):
    """Any in-order or out-of-order stream: each message is emitted at most once, one per topic a
    set, within the bound; queues stay within queue_size; every message is emitted, held or
    dropped."""
    sync = ApproximateTimeSync(2, qs, max_interval_ns=None if bound is None else bound * S)
    seen = set()
    for k, (t, topic) in enumerate(events):
        for s in sync.add(topic, t * S, (topic, k)) + (
            [] if k < len(events) - 1 else sync.flush()
        ):
            ids = [item for _, item in s]
            assert [i[0] for i in ids] == [0, 1]
            assert not seen & set(ids), "a message was used twice"
            seen |= set(ids)
            stamps = [st_ for st_, _ in s]
            if bound is not None:
                assert max(stamps) - min(stamps) <= bound * S
        assert max(sync.held()) <= qs
        assert sync.added == 2 * sync.emitted + sync.dropped + sum(sync.held())
        assert sync.dropped >= 0


# ------------------------------------------------------------------------------ the node's facade
def test_pair_synchronizer_approximate_uses_the_policy():
    ps = PairSynchronizer(SyncConfig(approximate=True, tolerance_ns=10_000_000, queue_size=5))
    assert ps.add("left", 20 * S, "L20") == []
    assert ps.add("right", 20 * S + 5_000_000, "R20") == []  # best so far: waits for proof
    assert ps.add("left", 21 * S, "L21") == [("L20", "R20", 20 * S)]  # the left stamp
    assert ps.add("right", 21 * S, "R21") == [("L21", "R21", 21 * S)]
    assert (
        ps.add("left", 30 * S, "L30") == [] and ps.add("right", 30 * S + 30_000_000, "R30") == []
    )  # > 10 ms
    assert ps.add("left", 31 * S, "L31") == []
    assert ps.dropped == 2 and ps.pending() == {"left": 1, "right": 0}


def test_pair_synchronizer_exact_unchanged():
    ps = PairSynchronizer(SyncConfig(queue_size=2))
    assert ps.add("left", 1, "l1") == [] and ps.add("left", 2, "l2") == []
    assert ps.add("right", 3, "r3") == []
    assert ps.add("left", 3, "l3") == [("l3", "r3", 3)]
    assert ps.dropped == 2 and ps.pending() == {
        "left": 0,
        "right": 0,
    }  # l1, l2 pruned by the match
    assert ps.add("right", 5, "r5") == [] and ps.add("right", 5, "r5b") == []  # duplicate replaces
    assert (
        ps.add("right", 6, "r6") == [] and ps.add("right", 7, "r7") == []
    )  # queue of 2: r5b dropped
    assert ps.dropped == 4 and ps.pending() == {"left": 0, "right": 2}
    assert ps.add("left", 6, "l6") == [("l6", "r6", 6)]
    assert ps.add("left", 7, "x") == [("x", "r7", 7)] and ps.flush() == []
    with pytest.raises(ValueError):
        ps.add("middle", 1, "m")


def test_stamp_cache_wait_for_ends_when_that_stamp_or_a_later_one_arrives():
    import threading

    c = StampCache(5)
    c.add(10, "a")
    assert c.wait_for(10, 0.0) and c.wait_for(5, 0.0)  # already there: no wait
    assert not c.wait_for(11, 0.05)  # nothing newer comes
    t = threading.Timer(0.05, lambda: (c.add(9, "old"), c.add(12, "b")))
    t.start()
    try:
        assert c.wait_for(11, 10.0)  # the later stamp ends the wait (an older one does not)
    finally:
        t.join()
    assert c.get(12) == ("b", True)
