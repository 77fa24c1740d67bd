"""What an onboard agent hears: its Zenoh handlers and its sensor subscriptions.

A mixin of :class:`onboard.agent.Agent` (its state is made in ``Agent.__init__``). The
handlers get messages the bus decoded (:mod:`onboard.bus`) and put them into the agent's
:class:`onboard.brain.Knowledge`, its tick queue or its stop flag; the neighbours' liveliness
tokens say which agents are gone or back. The sensor subscriptions follow the UAV: those within
r_s plus a look-ahead margin, the deltas declared by a background thread off the tick's path, and
in lockstep every sensor the next ticks can need declared in time (:meth:`_ensure_subscribed`).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from sprayswarm import keys, layout, wire

# the agent's log: one logger name for all of the agent's parts, so log filters and the tests
# that read an agent's log see one source
log = logging.getLogger("onboard.agent")

CLOCK_GRACE_PERIODS = 0.3
"""Real time: how long (in control periods) after the newest tick's readings an agent waits for
that tick's ClockTick before it runs the tick on the readings alone (a lost clock sample must
not cost a whole tick; the ground station publishes the tick just after the readings)."""


class AgentReceive:
    """The agent's Zenoh handlers and sensor subscriptions (mixed into :class:`onboard.agent.Agent`)."""

    # handlers get messages the bus decoded (once for every agent of a host that subscribes)
    def _on_sensor(self, msg: wire.SensorReading):
        now = self._now()
        self.know.reading(msg, now)
        self._note_reading(msg.tick, msg.t_s, now)

    def _on_batch(self, msg: wire.SensorBatch):
        now = self._now()
        self.know.batch(msg, now)
        self._note_reading(msg.tick, msg.t_s, now)

    def _note_reading(self, tick: int, t_s: float, now: float) -> None:
        """Real time: the newest tick a reading came for, and when (the stand-in for a lost
        ClockTick, :meth:`_tick_from_readings`). One tuple, replaced whole: the loop reads it unlocked."""
        if not self.lockstep and tick > self._newest_reading[0]:
            self._newest_reading = (tick, t_s, now)

    def _tick_from_readings(self):
        """Real time: a ``"sense"`` ClockTick for the newest tick readings came for, when its own
        ClockTick has not come :data:`CLOCK_GRACE_PERIODS` periods after them (lost on the way;
        the ground station sends the tick right after the readings); None otherwise."""
        k, t_s, at = self._newest_reading
        if self.lockstep or k <= self._tick_no or self._now() - at < CLOCK_GRACE_PERIODS * self.period:
            return None
        self.ticks_from_readings += 1
        return wire.ClockTick(tick=k, t_s=t_s, period_s=self.period, mode="realtime", phase="sense")

    def _neighbour_msg(self, msg):
        """A neighbour's state or cell (the bus decoded it and checked that it came on its own
        vehicle's key), or None: its own, or a vehicle not in this mission (dropped, counted)."""
        if msg.vehicle_id == self.vid:
            return None
        if msg.vehicle_id not in self.ids:
            n = self.drops.add("UnknownVehicle")
            log.log(logging.WARNING if n == 1 else logging.DEBUG, "dropped %s of vehicle %d (UnknownVehicle #%d)",
                    type(msg).__name__, msg.vehicle_id, n)
            return None
        if msg.vehicle_id in self._alive_again:  # a restarted agent: it is back
            self._alive_again.discard(msg.vehicle_id)
            self._lost_at.pop(msg.vehicle_id, None)
            self.know.unforget(msg.vehicle_id)
            log.warning("vehicle %d is back in the swarm", msg.vehicle_id)
        return msg

    # (every hosted agent runs these for every neighbour's message: a known neighbour that was
    # never lost takes the short way)
    def _on_state(self, msg: wire.UavState):
        if (msg.vehicle_id in self._others and not self._alive_again) or self._neighbour_msg(msg) is not None:
            self.know.state(msg, self._now())

    def _on_cell(self, msg: wire.UavCell):
        if (msg.vehicle_id in self._others and not self._alive_again) or self._neighbour_msg(msg) is not None:
            self.know.cell(msg, self._now())

    def _on_alive(self, sample):
        """A neighbour's liveliness token: gone (its agent died or left) or back (restarted)."""
        import zenoh

        try:
            info = keys.parse(str(sample.key_expr), self.name)
        except ValueError:
            return
        vid = info.id
        if info.kind != "uav_alive" or vid == self.vid or vid not in self.ids:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            if vid not in self._lost_at:
                self._lost_at[vid] = time.time()
                self._alive_again.discard(vid)
                self.know.forget(vid)
                # after the end every agent leaves: news to nobody (and a swarm of n agents
                # would log n² warnings, its logging lock the busiest in a large host)
                log.log(logging.DEBUG if self._mission_over else logging.WARNING,
                        "vehicle %d: its agent is gone (liveliness); planning without it", vid)
        elif vid in self._lost_at:
            self._alive_again.add(vid)

    def _on_clock(self, msg: wire.ClockTick):
        # the link watchdog counts from a tick's arrival, not from when the loop got to it: a
        # CPU-starved loop is late, not cut off, and a backlog must not hide a cut link
        now = self._now()
        if msg.phase == "sense" and self.last_clock_rx_s is not None:
            self._tick_gap_s += 0.2 * (now - self.last_clock_rx_s - self._tick_gap_s)
        self.last_clock_rx_s = now
        if msg.phase == "end":
            self._mission_over = True
        self.ticks.put(msg)

    def _on_command(self, msg: wire.Command):
        if msg.kind in ("abort", "stop"):
            log.warning("ground station command %s: %s", msg.kind, msg.reason, extra={"vehicle": self.vid})
            self.abort_reason = f"{msg.kind}: {msg.reason}"
            self.stop_evt.set()
            self.ticks.put(None)  # wake the loop

    def _update_sensor_subscriptions(self, scope, xy: np.ndarray) -> None:
        """Keep subscribed the sensors within r_s plus a look-ahead margin (several ticks at top
        speed), so a sensor is subscribed well before it comes into range. Declaring costs
        ~0.3 ms a key, so the deltas are applied by a background thread, off the tick's path."""
        speed = min(self.m.vehicle_model.max_speed_mps, self.params.max_speed_mps)
        margin = max(6.0 * speed * self.period, 0.05 * self.params.r_s)
        if self._sub_center is not None and np.hypot(*(xy - self._sub_center)) < margin / 3.0:
            return
        want = self._sensor_channels_near(xy)
        self._sub_center = xy.copy()
        if self._sub_thread is None:  # first call: synchronous, before the mission starts
            self._apply_subscriptions(scope, want)
            self._sub_thread = threading.Thread(target=self._subscription_worker, args=(scope,),
                                                name=f"subs-{self.vid}", daemon=True)
            self._sub_thread.start()
        else:
            self._sub_queue.put(want)

    def _channels_within(self, d: np.ndarray, radius_m: float) -> set[int]:
        """The channels of the sensors at distance ``d`` <= ``radius_m`` (marked, not sorted:
        this runs every tick)."""
        mark = np.zeros(self._n_channels, bool)
        mark[self.channel_of[d <= radius_m]] = True
        return set(np.flatnonzero(mark).tolist())

    def _apply_subscriptions(self, scope, want: set[int]) -> None:
        with self._declare_lock:  # the worker and the tick's own top-up never declare twice
            with self._sub_lock:
                have = set(self._sensor_subs)
            for sid in sorted(want - have):
                sub = scope.subscriber(layout.channel_key(self.m, sid), self._channel_cls, self._on_channel)
                with self._sub_lock:
                    self._sensor_subs[sid] = sub
                    self._declared_tick[sid] = self._tick_no
            for sid in have - want - self._must_have:
                with self._sub_lock:
                    sub = self._sensor_subs.pop(sid)
                    self._declared_tick.pop(sid, None)
                scope.release(sub)

    def _ensure_subscribed(self, scope, xy: np.ndarray) -> None:
        """Lockstep exactness: every sensor this UAV could need within the next ticks (r_s plus
        three ticks of travel) is subscribed now, synchronously if the worker lags, so it was
        declared at least two ticks before its reading is needed.

        The set is worked out for one more tick of travel and kept until the UAV has moved that
        far, so most ticks cost nothing here: it still holds every sensor within the radius of
        where the UAV is (the triangle inequality). It is made the worker's must-keep set under
        the declaration lock and its subscriptions checked then, so no release of the worker's
        can slip in between; the worker never releases a must-keep sensor after that."""
        speed = min(self.m.vehicle_model.max_speed_mps, self.params.max_speed_mps)
        step = speed * self.period
        if self._ensured_at is not None and np.hypot(*(xy - self._ensured_at)) <= step:
            return
        d = np.hypot(*(self.sensor_xy - xy).T)
        need = self._channels_within(d, self.params.r_s + 3.0 * step + step)
        with self._declare_lock:
            self._must_have = need
            with self._sub_lock:
                missing = sorted(need - set(self._sensor_subs))
            for sid in missing:
                sub = scope.subscriber(layout.channel_key(self.m, sid), self._channel_cls, self._on_channel)
                with self._sub_lock:
                    self._sensor_subs[sid] = sub
                    self._declared_tick[sid] = self._tick_no
        self._ensured_at = np.array(xy, float)

    def _subscription_worker(self, scope) -> None:
        # blocks until there is work: the agent's exit always puts None (agent_startup), and a
        # worker that polled woke five times a second for nothing, 64 of them in a host of 64
        while True:
            want = self._sub_queue.get()
            while not self._sub_queue.empty():  # only the latest target matters
                want = self._sub_queue.get_nowait()
            if want is None:
                return
            try:
                self._apply_subscriptions(scope, want)
            except Exception:  # noqa: BLE001 - keep the agent flying on a Zenoh hiccup
                log.exception("sensor subscription update failed")

    def subscribed(self) -> set[int]:
        with self._sub_lock:
            return set(self._sensor_subs)

    def _sensor_channels_near(self, xy: np.ndarray) -> set[int]:
        speed = min(self.m.vehicle_model.max_speed_mps, self.params.max_speed_mps)
        margin = max(6.0 * speed * self.period, 0.05 * self.params.r_s)
        d = np.hypot(*(self.sensor_xy - xy).T)
        return self._channels_within(d, self.params.r_s + margin)
