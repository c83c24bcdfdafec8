"""MapCache: versioning, gossip bookkeeping, multi-hop relay, order independence."""

from __future__ import annotations

import numpy as np

from common.messages import Array, CondensedMap, MapMessage
from robot_agent.cache import MapCache


def _cm(robot: int, version: int, n: int = 2) -> CondensedMap:
    """A tiny valid condensed map (identity information) of ``n`` landmarks."""
    m = 2 * n
    iu = np.triu_indices(m)
    return CondensedMap(
        robot=robot,
        version=version,
        landmark_ids=Array.of(np.arange(n), "<i8"),
        lin_point=Array.of(np.full((n, 2), float(version))),
        information_upper=Array.of(np.eye(m)[iu]),
        information_vector=Array.of(np.zeros(m)),
    )


def test_versioning():
    c = MapCache(owner=0)
    assert c.offer(_cm(1, 5), from_contact=1)
    assert not c.offer(_cm(1, 5), from_contact=1)  # duplicate
    assert not c.offer(_cm(1, 3), from_contact=2)  # older
    assert c.version(1) == 5
    assert c.offer(_cm(1, 9), from_contact=2)  # newer, relayed
    assert c.version(1) == 9
    assert c.decoded(1).version == 9
    np.testing.assert_array_equal(c.decoded(1).lin_point, np.full((2, 2), 9.0))
    assert c.set_own(_cm(0, 1))
    assert c.robots() == [0, 1] and c.others() == [1]
    assert c.versions() == {0: 1, 1: 9}
    assert (c.accepted, c.ignored) == (3, 2)


def test_outgoing_bookkeeping():
    c = MapCache(owner=0)
    c.set_own(_cm(0, 1))
    c.offer(_cm(2, 4), from_contact=2)
    c.offer(_cm(1, 3), from_contact=1)
    out = c.outgoing_for(1)
    # Sorted by origin; the contact's own map is never sent back to it.
    assert [(m.robot, m.version) for m in out] == [(0, 1), (2, 4)]
    assert c.outgoing_for(1) == []  # all marked sent
    out2 = c.outgoing_for(2)
    assert [(m.robot, m.version) for m in out2] == [(0, 1), (1, 3)]
    c.set_own(_cm(0, 2))
    assert [(m.robot, m.version) for m in c.outgoing_for(1)] == [(0, 2)]
    # A map received from a contact is known to it: not echoed back.
    c.offer(_cm(3, 1), from_contact=2)
    assert [(m.robot, m.version) for m in c.outgoing_for(2)] == [(0, 2)]
    assert [(m.robot, m.version) for m in c.outgoing_for(1)] == [(3, 1)]
    # A limit leaves the rest for later.
    c.set_own(_cm(0, 3))
    c.offer(_cm(4, 1), from_contact=4)
    first = c.outgoing_for(1, limit=1)
    assert [(m.robot, m.version) for m in first] == [(0, 3)]
    assert [(m.robot, m.version) for m in c.outgoing_for(1)] == [(4, 1)]


def test_limited_gossip_sends_own_then_newest_and_everything_eventually():
    c = MapCache(owner=5)
    for robot, version in [(1, 7), (2, 9), (3, 2), (4, 9)]:
        c.offer(_cm(robot, version), from_contact=robot)
    c.set_own(_cm(5, 1))
    sent = [[(m.robot, m.version) for m in c.outgoing_for(8, limit=2)] for _ in range(4)]
    # Own first (even though older), then newest versions, ties by origin.
    assert sent == [[(5, 1), (2, 9)], [(4, 9), (1, 7)], [(3, 2)], []]
    # A limit never changes what arrives in the end, only when: same set as unlimited.
    d = MapCache(owner=5)
    for robot, version in [(1, 7), (2, 9), (3, 2), (4, 9)]:
        d.offer(_cm(robot, version), from_contact=robot)
    d.set_own(_cm(5, 1))
    assert sorted(x for batch in sent for x in batch) == sorted(
        (m.robot, m.version) for m in d.outgoing_for(8)
    )


def _gossip_step(caches, links, step):
    """One lockstep round: every robot makes a new own version, sends to its contacts,
    then every robot applies what it received (delivered next step in a real run)."""
    for r, cache in caches.items():
        cache.set_own(_cm(r, step))
    inbox: dict[int, list[MapMessage]] = {r: [] for r in caches}
    for a, b in links:
        for src, dst in ((a, b), (b, a)):
            maps = caches[src].outgoing_for(dst)
            if maps:
                inbox[dst].append(MapMessage(sender=src, to=dst, step=step, maps=maps))
    for r, msgs in inbox.items():
        caches[r].receive_all(msgs)


def test_multi_hop_line():
    caches = {r: MapCache(r) for r in (0, 1, 2)}
    links = [(0, 1), (1, 2)]  # only neighbours talk
    _gossip_step(caches, links, 0)
    assert 2 not in caches[0] and 0 not in caches[2]
    _gossip_step(caches, links, 1)
    # Two hops: robot 0 now holds robot 2's map (relayed by 1), and vice versa.
    assert caches[0].version(2) == 0
    assert caches[2].version(0) == 0
    for _ in range(2, 6):
        _gossip_step(caches, links, _)
    assert caches[0].version(2) == 4 and caches[2].version(0) == 4  # one step behind per hop
    assert caches[0].version(1) == 5


def test_receive_order_independent():
    msgs = [
        MapMessage(sender=3, to=0, step=1, maps=[_cm(5, 2), _cm(3, 1)]),
        MapMessage(sender=1, to=0, step=1, maps=[_cm(5, 7), _cm(1, 1)]),
        MapMessage(sender=2, to=0, step=1, maps=[_cm(5, 4), _cm(0, 9)]),
    ]
    a, b = MapCache(0), MapCache(0)
    a.receive_all(msgs)
    b.receive_all(msgs[::-1])
    assert a.versions() == b.versions() == {1: 1, 3: 1, 5: 7}
    # What each contact is known to have does not depend on arrival order either.
    for c in (1, 2, 3):
        assert a.known_to(c) == b.known_to(c)
    assert a.known_to(2)[0] == 9  # our own map relayed back: known to the relay


def test_prime_keeps_a_decoded_form_only_for_the_cached_version():
    """A received map decoded by the agent's screen is kept as the entry's numpy form only
    if that entry is of its version; either way ``decoded`` equals a fresh decode."""
    from robot_agent.condense import from_message

    c = MapCache(0)
    c.offer(_cm(1, 3), from_contact=1)
    stale = from_message(_cm(1, 2))
    assert not c.prime(stale)
    fresh = from_message(_cm(1, 3))
    assert c.prime(fresh) and c.decoded(1) is fresh
    assert not c.prime(from_message(_cm(2, 1)))  # no entry of robot 2
    c.offer(_cm(1, 4), from_contact=1)
    d = c.decoded(1)
    assert d is not fresh and d.version == 4
    ref = from_message(_cm(1, 4))
    assert np.array_equal(d.ids, ref.ids) and np.array_equal(d.information, ref.information)
