"""One Zenoh session shared by the agents of a host, and each agent's view of it.

An agent declares its subscribers, publishers and liveliness token through an
:class:`AgentBus` (its view of a :class:`SharedSession`), never through the session itself:

* A key expression that several hosted agents subscribe to (the clock, the commands, the
  neighbours' states and cells, a sensor tile) gets **one** Zenoh subscriber. Each sample on
  it is decoded once and the same immutable message is handed to every agent subscribed, so
  eight agents cost one decode, not eight. What an agent learns still arrives only over
  Zenoh: the handler runs on what the session received.
* With several agents on the session, publications are delivered to the session's own
  subscribers as well as to the router (``Locality.ANY``): a hosted neighbour hears a state
  through Zenoh exactly as a remote one does. Alone on its session, an agent publishes
  remote-only, as before (no local subscriber wants its own samples).
* :meth:`AgentBus.close` releases everything that agent declared (its token goes, so the
  ground station and dashboards see it leave), while the session and the other agents stay.
* Each handler runs under its agent's label (:mod:`onboard.logtag`), so what it logs on the
  shared receive thread names the agent it speaks for.

A message on a vehicle's own key (``…/uav/<id>/…``) that names another vehicle is dropped and
counted (``IdMismatch``) once, for every agent. A handler that raises is logged and counted; it never stops the others (the dispatch loop
isolates every message).
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from sprayswarm import wire
from sprayswarm.zenoh_conf import Owner, SessionScope

from .logtag import SPEAKER, speaking_for

log = logging.getLogger(__name__)

__all__ = ["SharedSession", "AgentBus"]


class _Fanout:
    """One Zenoh subscriber on ``key``: decode each sample as ``cls`` once, then call every
    handler, each under its agent's label. The tuple of ``(label, handler)`` is replaced,
    never mutated, so the callback reads it unlocked."""

    def __init__(self, session: "SharedSession", key: str, cls: type):
        self.key, self.cls = key, cls
        self.handlers: tuple[tuple[str | None, Callable[[Any], None]], ...] = ()
        self.drops = session.drops
        self.per_uav = key.split("/")[2:3] == ["uav"]
        self.sub = session.scope.subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        msg = wire.decode_or_count(sample.payload.to_bytes(), self.drops, log, expected=self.cls,
                                   key=sample.key_expr)
        if msg is None:
            return
        vid = getattr(msg, "vehicle_id", None)
        if vid is not None and self.per_uav:  # …/uav/<id>/…: a vehicle speaks only for itself
            key_vid = str(sample.key_expr).split("/")[3:4]
            if key_vid != [str(vid)]:
                n = self.drops.add("IdMismatch")
                log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped %s of vehicle %s on %s (IdMismatch #%d)",
                        type(msg).__name__, vid, sample.key_expr, n)
                return
        outer = SPEAKER.set(None)
        try:
            for who, h in self.handlers:
                SPEAKER.set(who)  # (not a wrapper a handler: this runs for every agent of a host, every sample)
                try:
                    h(msg)
                except Exception:  # noqa: BLE001 - one agent's bug must not starve the others
                    n = self.drops.add("HandlerError")
                    log.log(logging.ERROR if n <= 3 else logging.DEBUG, "handler for %s failed", self.key,
                            exc_info=True)
        finally:
            SPEAKER.reset(outer)


class SharedSession:
    """A Zenoh session (a :class:`SessionScope`) that several agents use through views.

    ``shared``: more than one agent will use it, so publications reach local subscribers.
    ``ctl``: a second, quiet session for liveliness subscriptions (news of a dead agent must not
    queue behind a backlog of readings on the data session); None: the data session."""

    def __init__(self, scope: SessionScope, shared: bool, ctl: SessionScope | None = None):
        self.scope = scope
        self.ctl = ctl if ctl is not None else scope
        self.shared = shared
        self.drops = wire.DropCounter()
        self._fanouts: dict[tuple[str, type], _Fanout] = {}
        self._declaring: dict[tuple[str, type], threading.Event] = {}  # set once the fanout is in _fanouts
        self._lock = threading.Lock()

    def view(self, speaker: str | None = None) -> "AgentBus":
        """An agent's view; ``speaker`` labels what its handlers log (``agent3``)."""
        return AgentBus(self, speaker)

    def _subscribe(self, key: str, cls: type, handler: tuple) -> tuple[_Fanout, tuple]:
        """Add ``handler`` (its ``(label, function)``) to the fanout of ``(key, cls)``, declaring its Zenoh subscriber if
        it is the first. The declaration (a round trip to the router, tens of ms in a loaded
        host of 128 agents) is made outside the session's lock, so agents subscribing to other
        keys meanwhile do not queue behind it; one asking for the same key waits for it."""
        k = (key, cls)
        while True:
            with self._lock:
                f = self._fanouts.get(k)
                if f is not None:
                    f.handlers = (*f.handlers, handler)
                    return f, handler
                pending = self._declaring.get(k)
                if pending is None:
                    pending = self._declaring[k] = threading.Event()
                    break
            pending.wait()  # another agent is declaring it: then join its fanout
        try:
            f = _Fanout(self, key, cls)
        except BaseException:
            with self._lock:
                del self._declaring[k]
            pending.set()  # the next one tries for itself
            raise
        with self._lock:
            f.handlers = (*f.handlers, handler)
            self._fanouts[k] = f
            del self._declaring[k]
        pending.set()
        return f, handler

    def _unsubscribe(self, fanout: _Fanout, handler) -> None:
        with self._lock:
            hs = list(fanout.handlers)
            if handler in hs:
                hs.remove(handler)
            fanout.handlers = tuple(hs)
            if hs or self._fanouts.get((fanout.key, fanout.cls)) is not fanout:
                return
            del self._fanouts[(fanout.key, fanout.cls)]
        self.scope.release(fanout.sub)

    def subscriptions(self) -> int:
        """Zenoh subscribers this session holds for its agents (for tests and logs)."""
        with self._lock:
            return len(self._fanouts)


class AgentBus(Owner):
    """One agent's declarations on a :class:`SharedSession` (the same calls as a
    :class:`SessionScope`, but handlers get decoded messages)."""

    def __init__(self, shared: SharedSession, speaker: str | None = None):
        super().__init__()
        self.shared = shared
        self.speaker = speaker
        """The label its handlers log under (:mod:`onboard.logtag`), or None."""

    @property
    def drops(self) -> wire.DropCounter:
        return self.shared.drops

    def subscriber(self, key: str, cls: type, handler: Callable[[Any], None]):
        """``handler(msg)`` for every ``cls`` message on ``key``; returns a handle for
        :meth:`release`."""
        handle = self.shared._subscribe(key, cls, (self.speaker, handler))
        return self.own(handle, lambda: self.shared._unsubscribe(*handle))

    def publisher(self, key: str, *, lossless: bool = False):
        scope = self.shared.scope
        pub = scope.publisher(key, remote_only=not self.shared.shared, lossless=lossless)
        return self.own(pub, lambda: scope.release(pub))

    def ask(self, key: str, cls: type, timeout_s: float):
        """Query ``key`` once: the first ``cls`` reply decoded, ``False`` if the queryable
        answered with an error (it has nothing to give yet), None if nobody answered in
        ``timeout_s`` (or the reply was malformed: dropped, counted and logged)."""
        answer = None
        for reply in self.shared.scope.session.get(key, timeout=timeout_s):
            if reply.ok is None:
                answer = False
                continue
            try:
                return wire.decode(reply.ok.payload.to_bytes(), expected=cls)
            except wire.WireError as e:
                n = self.drops.add(type(e).__name__)
                log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped reply on %s: %s", key, e)
        return answer

    def live_tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens alive on ``key`` (a key expression), as the router
        knows them now (a liveliness query; none where the ACL forbids it)."""
        from sprayswarm.zenoh_conf import live_tokens

        return live_tokens(self.shared.ctl.session, key, timeout_s)

    def liveliness_token(self, key: str):
        scope = self.shared.scope
        token = scope.liveliness_token(key)
        return self.own(token, lambda: scope.release(token))

    def liveliness_subscriber(self, key: str, handler: Callable[[Any], None]):
        """``handler(sample)`` for every liveliness change (PUT: a token appeared, DELETE: it
        went) on ``key``, on the control session; each agent gets its own (they are rare)."""
        ctl = self.shared.ctl
        if self.speaker is not None:
            handler = speaking_for(self.speaker, handler)
        sub = ctl.liveliness_subscriber(key, handler)
        return self.own(sub, lambda: ctl.release(sub))

    def close(self) -> None:
        """Release everything this agent declared, newest first; idempotent."""
        self.undeclare_all()
