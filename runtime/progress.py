"""Progress bar on a terminal: simulated time, steps/s, ETA; silent when not a terminal."""
from __future__ import annotations

import sys
import time

from tqdm import tqdm


class Progress:
    def __init__(self, end_time: float, label: str, enabled: bool | None = None):
        if enabled is None:
            enabled = sys.stderr.isatty()
        self.enabled = enabled
        self.end_time = end_time
        self.start = time.perf_counter()
        self.steps = 0
        self.bar = tqdm(total=end_time, desc=label, unit="sim s", disable=not enabled,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| t={n:.3f}/{total:.3f} s "
                        "[{elapsed}<{remaining}{postfix}]", mininterval=0.25, file=sys.stderr,
                        leave=True)
        self._shown = 0.0

    def update(self, t: float, step: int, dt: float) -> None:
        self.steps = step
        if not self.enabled:
            return
        self.bar.update(min(t, self.end_time) - self._shown)
        self._shown = min(t, self.end_time)
        if step % 20 == 0:
            rate = step / max(time.perf_counter() - self.start, 1e-9)
            self.bar.set_postfix_str(f"{rate:.0f} steps/s, dt={dt:.2e}", refresh=False)

    def close(self) -> None:
        self.bar.close()
