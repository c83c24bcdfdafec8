"""Run ids: the prefix of every key of one run, so that two runs on one mesh never mix.

A module of its own (standard library only) so that the launcher, which starts the run's
processes and computes nothing, does not import the world and the agents to name a run.
"""

from __future__ import annotations

import uuid


def new_run_id() -> str:
    """A fresh run id ("r" and 12 hex digits); random, and used by no estimate."""
    return "r" + uuid.uuid4().hex[:12]
