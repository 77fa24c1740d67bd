"""An onboard agent's spray journal: what its pump has spent, kept across a restart.

A mixin of :class:`onboard.agent.Agent` (its state is made in ``Agent.__init__``). Every tick
the agent rewrites its journal (cumulative spray, the rate the pump was left at), atomically.
An agent restarted mid-mission reads it back, and at its first tick counts what its pump spent:
from the journal, or without one from its neighbours' spray ledgers, capped by the tank.
"""

from __future__ import annotations

import json
import logging
import os

import numpy as np

# the agent's log: one logger name for all of the agent's parts, so log filters and the tests
# that read an agent's log see one source
log = logging.getLogger("onboard.agent")


class AgentJournal:
    """The spray journal and the spray total after a restart (mixed into :class:`onboard.agent.Agent`)."""

    def _write_journal(self, k: int, t: float, rate: float) -> None:
        """The spray journal: this tick's cumulative spray and the rate the pump was left at."""
        path = self.opts.journal_path
        if not path:
            return
        tmp = f"{path}.tmp"
        try:
            with open(tmp, "w") as f:
                f.write(json.dumps({"vehicle_id": self.vid, "mission": self.name, "tick": k, "t_s": t,
                                    "sprayed": self.sprayed, "rate": rate, "period_s": self.period}))
            os.replace(tmp, path)
        except OSError as e:
            self._journal_errors = getattr(self, "_journal_errors", 0) + 1
            if self._journal_errors == 1:
                log.error("spray journal %s not written: %s", path, e)

    def read_journal(self) -> None:
        """The last life's journal, if this mission's: applied at the first tick (mission time
        is known then), see :meth:`_resume_spray_total`."""
        path = self.opts.journal_path
        if not path or not os.path.exists(path):
            return
        try:
            j = json.loads(open(path).read())
            if j.get("mission") == self.name and j.get("vehicle_id") == self.vid:
                self._journal_resume = (int(j["tick"]), float(j["t_s"]), float(j["sprayed"]), float(j["rate"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.error("spray journal %s unreadable (%s): counting the whole tank as spent", path, e)
            self._journal_resume = (0, 0.0, float(self.veh.tank_capacity) if np.isfinite(self.veh.tank_capacity)
                                    else 0.0, float(self.pump_max))

    def _resume_spray_total(self, k: int, t: float) -> None:
        """After a restart, before this UAV publishes anything: what its pump has spent. From
        the journal, the last life's total plus the most the pump can have sprayed since (left
        at its last rate until now); else (``"ledger"``) the newest entry of this UAV in its
        neighbours' spray ledgers plus the ledger's per-tick bound since. Capped by the tank."""
        resume, self._journal_resume = self._journal_resume, None
        if resume == "ledger":
            cells, _rx = self.know.neighbour_snapshot("cell")
            me, n = self.brain.index[self.vid], len(self.m.vehicles)
            entries = [(c.ledger_ticks[me], c.ledger_totals[me]) for c in cells.values() if len(c.ledger_ticks) == n]
            t_j, sprayed = max(entries) if entries else (0, 0.0)
            since = self.ledger_per_tick * max(0, k - t_j)
            how = f"the neighbours' ledgers (tick {t_j})"
        else:
            _k, t_j, sprayed, rate = resume
            since = rate * max(0.0, t - (t_j + self.period))
            how = f"the journal (t = {t_j:.2f} s)"
        self.sprayed = min(sprayed + since, self.veh.tank_capacity)
        if self.ledger is not None:  # this UAV's own entry is the first thing its ledger knows
            me = self.brain.index[self.vid]
            self.ledger[0][me], self.ledger[1][me] = k, self.sprayed
        log.warning("restarted: %.4f units sprayed before, from %s, and at most %.4f since: counting %.4f",
                    sprayed, how, since, self.sprayed)
