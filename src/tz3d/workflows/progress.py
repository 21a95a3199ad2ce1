"""Progress on stderr for the long stages (pass-bys, settlement loops)."""

from __future__ import annotations

import sys
import time


class Progress:
    """A tqdm progress bar on stderr (silent with --quiet)."""

    def __init__(self, quiet: bool, desc: str, unit: str = "step", min_interval_s: float = 0.5) -> None:
        self.bar = None
        self.min_interval_s = min_interval_s
        self.last = -float("inf")
        if not quiet:
            from tqdm import tqdm

            # MGT and other fractional totals are shown with two decimals, not as raw floats
            fmt = "{l_bar}{bar}| {n:.2f}/{total:.2f} " + unit + " [{elapsed}<{remaining}{postfix}]" \
                if unit == "MGT" else None
            self.bar = tqdm(total=0, desc=desc, unit=unit, file=sys.stderr, leave=False, bar_format=fmt)

    def __call__(self, done: float, total: float, postfix: str | None = None) -> None:
        if self.bar is None:
            return
        now = time.monotonic()
        if now - self.last < self.min_interval_s and done < total:
            return  # throttled: at most two redraws a second
        self.last = now
        self.bar.total = total
        self.bar.n = done
        if postfix:
            self.bar.set_postfix_str(postfix, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
