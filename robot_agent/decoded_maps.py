"""Received condensed maps in numpy form, decoded once for every agent that shares them.

A map version travels to many robots: in a pool (``ddfsim agent --robots 0-24``) each of
the agents it reaches decoded it, factored its information (the screen's positive
definiteness check) and derived its mean, covariance blocks and square-root information
again, each on its own copy. :class:`DecodedMaps` keeps the :class:`Condensed` of the
newest few versions of each robot's map, so the agents of one process share one object per
(robot, version), and with it every quantity cached on it.

A hit must be the same message, not only the same key: the stored CondensedMap is compared
field by field (the arrays' bytes included), so a corrupt or forged copy that reuses a
(robot, version) is decoded on its own and never takes, nor gives, the other's numbers. The
shared object is never written: :class:`Condensed` is frozen and its users derive new maps
(:meth:`Condensed.marginal`, :meth:`Condensed.centroids`) rather than edit one. Decoding is
deterministic, so sharing changes no estimate (tests/test_decoded_maps.py, and the pool
against memory mode in tests/test_modes.py).

Pure module.
"""

from __future__ import annotations

from common.messages import CondensedMap

from .condense import Condensed, from_message


class DecodedMaps:
    """(robot, version) -> the numpy form of that map, for up to ``versions`` versions of
    each robot's map (the newest ones seen; an agent still behind asks for an older one)."""

    def __init__(self, versions: int = 3) -> None:
        if versions < 1:
            raise ValueError(f"versions: {versions} must be >= 1")
        self.versions = int(versions)
        # robot -> version -> (the message, its numpy form)
        self._maps: dict[int, dict[int, tuple[CondensedMap, Condensed]]] = {}
        self.hits = 0
        self.misses = 0

    def get(self, cm: CondensedMap) -> Condensed:
        """The numpy form of ``cm`` (a validated message): the shared one when the same
        message was decoded before, else decoded now (and kept when it is among the newest
        ``versions`` of its robot)."""
        robot, version = int(cm.robot), int(cm.version)
        held = self._maps.setdefault(robot, {})
        entry = held.get(version)
        if entry is not None and (entry[0] is cm or entry[0] == cm):
            self.hits += 1
            return entry[1]
        self.misses += 1
        decoded = from_message(cm)
        if entry is None:
            held[version] = (cm, decoded)
            if len(held) > self.versions:
                del held[min(held)]
        return decoded

    def __len__(self) -> int:
        return sum(len(v) for v in self._maps.values())
