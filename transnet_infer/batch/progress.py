"""A progress bar with frames per second: tqdm when installed, else one rewritten line on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """Progress over ``total`` frames of which ``initial`` were already done.

    Shown on stderr only when ``enabled`` (the CLI enables it when stdout is a terminal);
    otherwise every method is a no-op.
    """

    def __init__(self, total: int, initial: int, enabled: bool, desc: str = "predict"):
        self.enabled = enabled
        self._bar = None
        self._total = total
        self._count = initial
        self._initial = initial
        self._failed = 0
        self._start = time.perf_counter()
        self._desc = desc
        if not enabled:
            return
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self._bar = tqdm(total=total, initial=initial, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)

    def update(self, failed: bool) -> None:
        """One more frame finished (``failed``: it became an error line)."""
        self._count += 1
        self._failed += int(failed)
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
            if self._failed:
                self._bar.set_postfix(failed=self._failed, refresh=False)
            return
        elapsed = time.perf_counter() - self._start
        fps = (self._count - self._initial) / elapsed if elapsed > 0 else 0.0
        sys.stderr.write(f"\r{self._desc}: {self._count}/{self._total} frames, {fps:.2f} frames/s, "
                         f"{self._failed} failed")
        sys.stderr.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        else:
            sys.stderr.write("\n")
            sys.stderr.flush()
