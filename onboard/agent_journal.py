"""An onboard agent's spray journal: what its pump has spent, kept across a restart.

A mixin of :class:`onboard.agent.Agent` (its state is made in ``Agent.__init__``). Every tick
the agent appends one JSON line to its journal (cumulative spray, the rate the pump was left
at): one ``write`` on a file kept open, not a new file renamed into place (four system calls
and an inode a tick, for every agent of a host). A line is written whole or, if the machine
loses power mid-write, cut short; the reader takes the last whole line. At
:data:`COMPACT_BYTES` the file is replaced, atomically, by its last line. An agent restarted
mid-mission reads it back, and at its first tick counts what its pump spent: from the journal,
or without one from its neighbours' spray ledgers, capped by the tank.
"""

from __future__ import annotations

import json
import logging
import os

import numpy as np

# the agent's log: one logger name for all of the agent's parts, so log filters and the tests
# that read an agent's log see one source
log = logging.getLogger("onboard.agent")

COMPACT_BYTES = 1 << 20
"""A journal this long is replaced by its last record (about 10,000 ticks of one agent)."""

_FIELDS = ("vehicle_id", "mission", "tick", "t_s", "sprayed", "rate")


def last_record(path: str) -> dict | None:
    """The journal's last whole record (a JSON object with every field), or None if it has none."""
    with open(path, "rb") as f:
        lines = f.read().splitlines()
    for line in reversed(lines):
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line cut short by a crash
        if isinstance(rec, dict) and all(k in rec for k in _FIELDS):
            return rec
    return None


class AgentJournal:
    """The spray journal and the spray total after a restart (mixed into :class:`onboard.agent.Agent`)."""

    _journal_fd: int | None = None
    _journal_bytes = 0

    def _write_journal(self, k: int, t: float, rate: float) -> None:
        """The spray journal: this tick's cumulative spray and the rate the pump was left at."""
        path = self.opts.journal_path
        if not path:
            return
        line = (json.dumps({"vehicle_id": self.vid, "mission": self.name, "tick": k, "t_s": t,
                            "sprayed": self.sprayed, "rate": rate, "period_s": self.period}) + "\n").encode()
        try:
            if self._journal_fd is not None and self._journal_bytes + len(line) > COMPACT_BYTES:
                self.close_journal()  # the next tick opens the file that holds this record alone
                tmp = f"{path}.tmp"
                with open(tmp, "wb") as f:
                    f.write(line)
                os.replace(tmp, path)  # the whole history gives way to this record at once
                return
            if self._journal_fd is None:
                self._journal_fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
                self._journal_bytes = os.fstat(self._journal_fd).st_size
            self._journal_bytes += os.write(self._journal_fd, line)
        except OSError as e:
            self._journal_errors = getattr(self, "_journal_errors", 0) + 1
            if self._journal_errors == 1:
                log.error("spray journal %s not written: %s", path, e)

    def close_journal(self) -> None:
        fd, self._journal_fd = self._journal_fd, None
        if fd is not None:
            os.close(fd)

    def read_journal(self) -> None:
        """The last life's journal, if this mission's: applied at the first tick (mission time
        is known then), see :meth:`_resume_spray_total`."""
        path = self.opts.journal_path
        if not path or not os.path.exists(path):
            return
        try:
            j = last_record(path)
            if j is None:
                raise ValueError("no whole record in it")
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
