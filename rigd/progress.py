"""Progress bars for long commands (tqdm), on stderr and only on a terminal, so pipes and
--json output stay clean. RIGD_PROGRESS=1 shows them anyway (tests, logs)."""
from __future__ import annotations

import os
import sys


def bar(total: float | None = None, desc: str = "", unit: str = "it"):
    from tqdm import tqdm
    disable = False if os.environ.get("RIGD_PROGRESS") == "1" else None   # None: off unless a TTY
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=disable, leave=False,
                dynamic_ncols=True, mininterval=0.5)
