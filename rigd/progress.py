"""Progress bars for long commands (tqdm), on stderr and only on a terminal, so pipes and
--json output stay clean. RIGD_PROGRESS=1 shows them anyway (tests, logs)."""
from __future__ import annotations

import os
import sys


def bar(total: float | None = None, desc: str = "", unit: str = "it"):
    from tqdm import tqdm

    class _Bar(tqdm):
        # tqdm skips redraws closer than mininterval, so jobs that finish together (two
        # cores) would leave the bar at 50 %; the last state is drawn before it goes.
        def close(self):
            if not self.disable and not getattr(self, "_rigd_final_drawn", False):
                self._rigd_final_drawn = True
                self.refresh()
            super().close()

    disable = False if os.environ.get("RIGD_PROGRESS") == "1" else None   # None: off unless a TTY
    return _Bar(total=total, desc=desc, unit=unit, file=sys.stderr, disable=disable, leave=False,
                dynamic_ncols=True, mininterval=0.5)
