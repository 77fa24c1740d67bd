"""The tlog writer of an autopilot link (:class:`sprayswarm.tlog.TlogWriter`, shared with
the MAVSDK tap and the mocks; appended to, so a restarted agent's tlog covers both lives).
The link's threads are in :mod:`.link_loop`.
"""

from __future__ import annotations

from sprayswarm.tlog import TlogWriter

__all__ = ["TlogWriter"]
