"""Which agent a log line speaks for, in a process that hosts several.

A lone agent's lines all speak for it (``agent3 INFO …``). In an agent host most of an
agent's work runs on threads it shares with the others: the host loop steps every agent's
ticks, a Zenoh receive thread runs every agent's handler for a sample, one MAVLink receiver
reads every link. A line logged there used to carry that thread's name (``host-loop``,
``Dummy-3``), so "restarted: 0.54 units sprayed before" or "vehicle 1 is back in the swarm"
did not say which agent had found it. Each of those places now runs an agent's work under
its label (:func:`speaking_for`), and the host's log format shows it
(:class:`SpeakerFilter`, ``%(speaker)s``); what runs for no agent in particular (a sample
that fails to decode before any handler sees it) keeps its thread's name.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextvars import ContextVar
from typing import Any

__all__ = ["SPEAKER", "SpeakerFilter", "agent_label", "speaking_for"]

SPEAKER: ContextVar[str | None] = ContextVar("sprayswarm_speaker", default=None)
"""The label (``agent3``) of the agent whose work the current thread runs, if any."""


def agent_label(vid: int) -> str:
    """The name an agent's log lines, its thread and its host-loop steps go by (``agent3``),
    as a lone agent's own lines are prefixed."""
    return f"agent{vid}"


class SpeakerFilter(logging.Filter):
    """Gives every record a ``speaker``: the agent the line speaks for, else its thread's name.
    Installed on the host process's handlers (a logger's filter would miss the records its
    children propagate)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.speaker = SPEAKER.get() or record.threadName
        return True


def speaking_for(label: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` run under ``label``: what it logs names that agent, whichever thread calls it."""
    set_, reset = SPEAKER.set, SPEAKER.reset

    def call(*args: Any, **kwargs: Any) -> Any:
        token = set_(label)
        try:
            return fn(*args, **kwargs)
        finally:
            reset(token)

    call.__wrapped__ = fn  # type: ignore[attr-defined]
    return call
