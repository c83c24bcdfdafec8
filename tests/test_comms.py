"""Links against a brute-force per-pair check; MessageQueue semantics: no link, drop rate,
delay, byte budget (FIFO, shared by both directions, large messages span steps), order,
counters."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely

from common.config import Config
from world_server.comms import MessageQueue, link_set, links
from world_server.scenario import make_scenario


def _brute_links(pos, obstacles, rng_m, los):
    out = []
    for i, j in itertools.combinations(range(len(pos)), 2):
        if math.dist(pos[i], pos[j]) > rng_m:
            continue
        if los and np.any(pos[i] != pos[j]):
            seg = shapely.LineString([pos[i], pos[j]])
            if any(shapely.relate_pattern(seg, p, "T********") for p in obstacles):
                continue
        out.append((i, j))
    return out


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("los", [True, False])
def test_links_equal_brute_force(seed, los):
    cfg = Config().with_overrides({"world.obstacles": 10, "world.obstacle_edge_mean": 3.0,
                                   "run.seed": seed})
    sc = make_scenario(cfg)
    g = np.random.default_rng(seed)
    pts = g.uniform(0, 20, (200, 2))
    pts = pts[~shapely.dwithin(sc.obstacle_union, shapely.points(pts), 0.01)][:40]
    # Some pairs exactly through or along obstacle corners (touching is no cut).
    c = np.concatenate(sc.obstacle_corners)
    pts = np.vstack([pts, c[:4] + [[0.5, 0.5]], c[:4] - [[0.5, 0.5]]])
    pts = pts[~shapely.dwithin(sc.obstacle_union, shapely.points(pts), 1e-6)]
    want = _brute_links(pts, sc.obstacles, 8.0, los)
    for obstacles in (sc.line_of_sight, sc.tree, list(sc.obstacles)):
        got = links(pts, obstacles, 8.0, los)
        assert got.dtype == np.int64 and got.shape[1] == 2
        assert [tuple(p) for p in got.tolist()] == want  # sorted, i < j
    assert len(want) > 20
    if los:
        assert len(want) < len(_brute_links(pts, sc.obstacles, 8.0, False))


def test_links_through_corner_and_along_edge_are_not_cut():
    box = shapely.box(0.0, 0.0, 1.0, 1.0)
    pos = np.array([[-1.0, -1.0], [2.0, 2.0], [-1.0, 0.0], [2.0, 0.0], [0.5, 3.0]])
    got = {tuple(p) for p in links(pos, [box], 10.0, True).tolist()}
    assert (0, 1) not in got  # the diagonal crosses the interior
    assert (2, 3) in got  # along the bottom edge: boundary only
    assert (1, 4) in got and (0, 2) in got
    # (0, 2) -> (2, 0) touches only the corner (1, 1); (-1, 2) -> (2, -1) cuts through.
    pos2 = np.array([[0.0, 2.0], [2.0, 0.0], [-1.0, 2.0], [2.0, -1.0]])
    got2 = links(pos2, [box], 10.0, True).tolist()
    assert [0, 1] in got2 and [2, 3] not in got2


def test_links_empty_and_no_obstacles():
    assert links(np.zeros((0, 2)), None, 5.0, True).shape == (0, 2)
    assert links(np.zeros((1, 2)), None, 5.0, True).shape == (0, 2)
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0 + 1e-9]])
    assert links(pos, None, 5.0, True).tolist() == [[0, 1], [1, 2]]
    assert links(pos, [], 5.0, True).tolist() == [[0, 1], [1, 2]]


def _queue(**over) -> MessageQueue:
    cfg = Config().with_overrides({f"comms.{k}": v for k, v in over.items()})
    return MessageQueue(cfg.comms, np.random.default_rng(0))


ALL = frozenset({(0, 1), (0, 2), (1, 2), (2, 3)})


def test_no_link_and_self():
    q = _queue()
    assert q.submit(0, 0, 3, "x", 10, ALL) == "no_link"
    assert q.submit(0, 1, 1, "x", 10, ALL) == "no_link"
    assert q.submit(0, 1, 0, "x", 10, ALL) == "queued"  # (0, 1) as an unordered pair
    assert q.counters.no_link == 2 and q.counters.queued == 1
    assert q.deliver(0) == {}
    assert q.deliver(1) == {0: [("x", 10)]}


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_delay_delivers_into_step_k_plus_1_plus_d(delay):
    q = _queue(delay_steps=delay)
    got = {}
    for t in range(12):
        d = q.deliver(t)
        if d:
            got[t] = d
        if t in (2, 5):
            assert q.submit(t, 2, 1, f"m{t}", 5, ALL) == "queued"
    assert got == {3 + delay: {1: [("m2", 5)]}, 6 + delay: {1: [("m5", 5)]}}
    assert q.pending == 0 and q.counters.delivered == 2


def test_drop_rate_statistics():
    p = 0.3
    q = _queue(drop_probability=p)
    n = 20000
    status = [q.submit(0, 0, 1, i, 1, ALL) for i in range(n)]
    dropped = status.count("dropped")
    assert dropped == q.counters.dropped
    assert abs(dropped / n - p) < 4 * math.sqrt(p * (1 - p) / n)
    got = q.deliver(1)[1]
    assert len(got) == n - dropped
    # Survivors keep submit order.
    ids = [m for m, _ in got]
    assert ids == sorted(ids)
    # Deterministic given the generator.
    q2 = _queue(drop_probability=p)
    assert [q2.submit(0, 0, 1, i, 1, ALL) for i in range(n)] == status


def test_delivery_sorted_by_sender_then_submit_order():
    q = _queue()
    q.submit(0, 2, 0, "c1", 1, ALL)
    q.submit(0, 1, 0, "b1", 1, ALL)
    q.submit(0, 2, 0, "c2", 1, ALL)
    q.submit(0, 1, 0, "b2", 1, ALL)
    q.submit(0, 0, 1, "a1", 1, ALL)
    out = q.deliver(1)
    assert [m for m, _ in out[0]] == ["b1", "b2", "c1", "c2"]
    assert [m for m, _ in out[1]] == ["a1"]


def test_byte_budget_fifo_waits_and_large_messages_span_steps():
    q = _queue(byte_budget=100)
    for i, n in enumerate([60, 30, 30, 250, 10]):
        q.submit(0, 0, 1, f"m{i}", n, ALL)
    delivered = {t: [m for m, _ in q.deliver(t).get(1, [])] for t in range(1, 8)}
    # Step 1: 60 + 30 fit; the pipe (100 B per step, FIFO) sends the first 10 B of the
    # third (30 B), which completes at step 2.
    assert delivered[1] == ["m0", "m1"]
    assert delivered[2] == ["m2"]
    # 250 B: 80 B at step 2, 100 at 3, the last 70 at 4, then the 10 B message also at 4.
    assert delivered[3] == []
    assert delivered[4] == ["m3", "m4"]
    assert all(not delivered[t] for t in (5, 6, 7))
    assert q.counters.bytes_delivered == 380
    assert q.counters.bytes_per_link == {(0, 1): 380}


def test_byte_budget_is_per_unordered_link_and_links_are_independent():
    q = _queue(byte_budget=100)
    q.submit(0, 0, 1, "fwd", 80, ALL)
    q.submit(0, 1, 0, "back", 80, ALL)  # same link, other direction: waits
    q.submit(0, 2, 3, "other", 100, ALL)  # another link: its own budget
    d1 = q.deliver(1)
    assert d1 == {1: [("fwd", 80)], 3: [("other", 100)]}
    assert q.deliver(2) == {0: [("back", 80)]}
    assert q.counters.bytes_per_link == {(0, 1): 160, (2, 3): 100}
    assert q.counters.messages_per_link == {(0, 1): 2, (2, 3): 1}


def test_budget_with_delay_and_no_banked_credit():
    q = _queue(byte_budget=50, delay_steps=2)
    # An idle link saves no credit: nothing is due before step 3.
    q.submit(0, 0, 1, "a", 100, ALL)
    assert [q.deliver(t) for t in range(0, 4)] == [{}, {}, {}, {}]
    assert q.deliver(4) == {1: [("a", 100)]}


def test_accepted_messages_survive_a_broken_link():
    q = _queue(delay_steps=2)
    q.submit(0, 0, 1, "x", 1, ALL)
    assert q.submit(1, 0, 1, "y", 1, frozenset()) == "no_link"
    assert [q.deliver(t) for t in range(4)] == [{}, {}, {}, {1: [("x", 1)]}]


def test_deliver_must_advance_and_skipped_steps_are_transmitted():
    q = _queue(byte_budget=10)
    q.submit(0, 0, 1, "a", 25, ALL)
    q.deliver(0)
    with pytest.raises(ValueError):
        q.deliver(0)
    # Steps 1..3 transmit 10 B each: done by step 3, handed out at the next call.
    assert q.deliver(5) == {1: [("a", 25)]}
    with pytest.raises(ValueError):
        q.submit(2, 0, 1, "late", 1, ALL)


def test_link_set_from_array():
    arr = np.array([[0, 1], [3, 2]])
    assert link_set(arr) == frozenset({(0, 1), (2, 3)})
    q = _queue()
    assert q.submit(0, 1, 0, "a", 1, np.array([[0, 1]])) == "queued"
    assert q.submit(0, 1, 2, "b", 1, np.array([[0, 1]])) == "no_link"
