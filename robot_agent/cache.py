"""The map cache of one robot: the newest condensed map of every robot it has heard of.

Entries arrive directly (from the origin robot) or relayed (a contact forwarding a map it
cached). A newer version of a robot's map replaces the older one; an older or equal version
is ignored. Each map holds only its origin robot's own measurements, so the neighborhood
can be rebuilt from any subset of entries without double counting.

Gossip bookkeeping, per contact: for each origin robot, the newest version that contact is
known to have, because we sent it or because we received it from that contact. On
contact, :meth:`MapCache.outgoing_for` returns every entry (own map included) newer than
that, in origin order, and marks them as sent: so maps travel multi-hop, one hop per step
of contact, and nothing is sent twice. A sent message that the link later drops is not
resent until a newer version exists (every condense makes one).

A robot that starts over (it rejoined without a checkpoint, ``MapMessage.started_over``)
has nothing: a contact that hears so forgets what it sent it, and owes it the last map of
its own it cached from before (the paper's resilience argument: a robot's map outlives
it in its neighbours' caches). That map goes back first, before any other, and the
started-over robot keeps it apart (:attr:`MapCache.returned`) to take back into its own
local map (robot_agent/agent.py). A cache that gets the robot's new map by relay before it
hears it started over replaces the old one and has nothing to give back.

Deterministic: iteration and outgoing lists are sorted by origin robot id; a batch of
delivered messages is applied in (sender, step) order, maps within in (robot, version)
order (:meth:`MapCache.receive_all`).

Pure module.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from common.messages import CondensedMap, MapMessage

from .condense import Condensed, from_message

# How many times a contact that started over is sent its own old map back, on as many
# contacts: a copy the link drops (comms.drop_probability) is not the only one.
OWED_SENDS = 3


class MapCache:
    """Newest CondensedMap per origin robot, with per-contact gossip bookkeeping.

    ``owner``: this robot's id; its own map goes in with :meth:`set_own` (or :meth:`offer`).
    ``decode``: a message's numpy form (default :func:`from_message`; the agents of a pool
    pass their shared :meth:`DecodedMaps.get <robot_agent.decoded_maps.DecodedMaps.get>`).
    """

    def __init__(
        self, owner: int, decode: Callable[[CondensedMap], Condensed] = from_message
    ) -> None:
        self.owner = int(owner)
        self._decode = decode
        self._maps: dict[int, CondensedMap] = {}
        self._decoded: dict[int, Condensed] = {}
        # contact -> origin -> newest version that contact has (sent or received from it)
        self._known: dict[int, dict[int, int]] = {}
        # contact -> the step it last said it started over at (MapMessage.started_over)
        self._started_over: dict[int, int] = {}
        # contact -> its own map from before it started over, and how many more times to
        # send it back (OWED_SENDS in all: a message the link drops must not lose it)
        self._owed: dict[int, tuple[CondensedMap, int]] = {}
        # This robot started over at ``started_over`` (None: never); ``returned`` is the
        # newest map of its own from before that its contacts sent back.
        self.started_over: int | None = None
        self.returned: CondensedMap | None = None
        self.accepted = 0
        self.ignored = 0

    # --- queries --------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._maps)

    def __contains__(self, robot: int) -> bool:
        return int(robot) in self._maps

    def robots(self) -> list[int]:
        """Origin robots with an entry, ascending (own included if set)."""
        return sorted(self._maps)

    def others(self) -> list[int]:
        """Origin robots with an entry other than the owner, ascending."""
        return [r for r in sorted(self._maps) if r != self.owner]

    def get(self, robot: int) -> CondensedMap | None:
        return self._maps.get(int(robot))

    def version(self, robot: int) -> int | None:
        cm = self._maps.get(int(robot))
        return None if cm is None else cm.version

    def versions(self) -> dict[int, int]:
        """Origin robot -> cached version, in origin order."""
        return {r: self._maps[r].version for r in sorted(self._maps)}

    def decoded(self, robot: int) -> Condensed | None:
        """The numpy form of an entry, decoded once per version (its derived quantities,
        e.g. covariance blocks and square-root information, are cached on it)."""
        r = int(robot)
        cm = self._maps.get(r)
        if cm is None:
            return None
        d = self._decoded.get(r)
        if d is None or d.version != cm.version:
            d = self._decode(cm)
            self._decoded[r] = d
        return d

    def prime(self, decoded: Condensed) -> bool:
        """Keep ``decoded`` as the numpy form of the cached entry of its robot when that
        entry has its version (a received map its screen already decoded, so it is not
        decoded twice). Returns whether it was kept."""
        r = int(decoded.robot)
        cm = self._maps.get(r)
        if cm is None or cm.version != decoded.version:
            return False
        self._decoded[r] = decoded
        return True

    def known_to(self, contact: int) -> dict[int, int]:
        """Origin -> newest version ``contact`` is known to have (a copy)."""
        return dict(self._known.get(int(contact), {}))

    # --- updates --------------------------------------------------------------------

    def _mark(self, contact: int, origin: int, version: int) -> None:
        known = self._known.setdefault(int(contact), {})
        if known.get(origin, -1) < version:
            known[origin] = version

    def offer(self, cm: CondensedMap, from_contact: int | None = None) -> bool:
        """Insert ``cm`` if it is newer than the cached entry of its robot.

        ``from_contact``: the robot it was received from (None: made here). The contact
        then is known to have this version, accepted or not. Returns whether the cache
        changed.
        """
        origin = int(cm.robot)
        if from_contact is not None:
            self._mark(int(from_contact), origin, int(cm.version))
        old = self._maps.get(origin)
        if old is not None and old.version >= cm.version:
            self.ignored += 1
            return False
        self._maps[origin] = cm
        self._decoded.pop(origin, None)
        self.accepted += 1
        return True

    def set_own(self, cm: CondensedMap) -> bool:
        """Insert the owner's newest condensed map."""
        if int(cm.robot) != self.owner:
            raise ValueError(f"own map of robot {cm.robot} given to the cache of {self.owner}")
        return self.offer(cm)

    def receive(self, mm: MapMessage) -> int:
        """Apply one delivered MapMessage; returns how many of its maps were accepted.

        A map of the owner relayed back is ignored (the own map is always the newest),
        except one from before the owner started over: the newest such is kept as
        :attr:`returned`. A sender that says it started over (later than it said before)
        is sent everything again, and first the map of its own this cache holds from
        before then.
        """
        sender = int(mm.sender)
        if mm.started_over is not None and mm.started_over > self._started_over.get(sender, -1):
            self._started_over[sender] = int(mm.started_over)
            self._known.pop(sender, None)
            old = self._maps.get(sender)
            if old is not None and old.version < mm.started_over:
                self._owed[sender] = (old, OWED_SENDS)
        n = 0
        for cm in sorted(mm.maps, key=lambda c: (c.robot, c.version)):
            if int(cm.robot) == self.owner:
                self._mark(sender, self.owner, int(cm.version))
                if self.started_over is not None and cm.version < self.started_over and (
                        self.returned is None or cm.version > self.returned.version):
                    self.returned = cm
                continue
            n += self.offer(cm, from_contact=sender)
        return n

    def receive_all(self, messages: Iterable[MapMessage]) -> int:
        """Apply a step's deliveries in (sender, step) order: arrival order never matters."""
        return sum(self.receive(mm) for mm in sorted(messages, key=lambda m: (m.sender, m.step)))

    def outgoing_for(self, contact: int, limit: int | None = None) -> list[CondensedMap]:
        """Entries (own included) newer than what ``contact`` has, by origin; marks them sent.

        The contact's own map is never sent back to it, except the one owed to a contact
        that started over (first of all, on ``OWED_SENDS`` calls). ``limit``: at most this many maps
        (``agent.gossip_max_maps``), the owner's first, then the newest versions (ties by
        origin): the freshest information travels first and the rest on a later call. With
        a limit the work of receiving is bounded by the number of contacts, not the team
        (unlimited, every new version of every robot's map reaches every robot).
        """
        c = int(contact)
        known = self._known.setdefault(c, {})
        out: list[CondensedMap] = []
        owed = self._owed.pop(c, None)
        if owed is not None:
            out.append(owed[0])
            if owed[1] > 1:
                self._owed[c] = (owed[0], owed[1] - 1)
            if limit is not None and len(out) >= limit:
                return out
        order = sorted(self._maps)
        if limit is not None:
            order.sort(key=lambda r: (r != self.owner, -self._maps[r].version, r))
        for origin in order:
            if origin == c:
                continue
            cm = self._maps[origin]
            if known.get(origin, -1) >= cm.version:
                continue
            out.append(cm)
            known[origin] = cm.version
            if limit is not None and len(out) >= limit:
                break
        return out

    def forget(self, robot: int) -> None:
        """Drop a robot's entry (e.g. a policy of forgetting the long-unheard)."""
        self._maps.pop(int(robot), None)
        self._decoded.pop(int(robot), None)
