"""Progress on stderr for the long stages (pass-bys, settlement loops)."""

from __future__ import annotations

import sys
import time

PLAIN_INTERVAL_S = 10.0  # not a terminal (a log file, CI): one plain line at most this often


class Progress:
    """A tqdm progress bar on stderr when it is a terminal; otherwise plain periodic lines
    ("3d pass-by: 1200/4404 step (27 %), 12 s"), which a log file can hold; silent with --quiet."""

    def __init__(self, quiet: bool, desc: str, unit: str = "step", min_interval_s: float = 0.5,
                 stream=None) -> None:
        self.bar = None
        self.desc, self.unit = desc, unit
        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        self.plain = not quiet and not getattr(self.stream, "isatty", lambda: False)()
        self.min_interval_s = PLAIN_INTERVAL_S if self.plain else min_interval_s
        self.last = -float("inf")
        self.t0 = time.monotonic()
        self.finished = False
        if not quiet and not self.plain:
            from tqdm import tqdm

            # MGT and other fractional totals are shown with two decimals, not as raw floats
            fmt = "{l_bar}{bar}| {n:.2f}/{total:.2f} " + unit + " [{elapsed}<{remaining}{postfix}]" \
                if unit == "MGT" else None
            self.bar = tqdm(total=0, desc=desc, unit=unit, file=self.stream, leave=False, bar_format=fmt)

    def _line(self, done: float, total: float, postfix: str | None) -> None:
        count = f"{done:.2f}/{total:.2f}" if self.unit == "MGT" else f"{done:g}/{total:g}"
        share = f" ({100 * done / total:.0f} %)" if total else ""
        tail = f", {postfix}" if postfix else ""
        print(f"{self.desc}: {count} {self.unit}{share}, {time.monotonic() - self.t0:.0f} s{tail}", file=self.stream,
              flush=True)

    def __call__(self, done: float, total: float, postfix: str | None = None) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        end = total and done >= total
        if now - self.last < self.min_interval_s and not end:
            return  # throttled: at most two redraws a second (a plain line every 10 s)
        self.last = now
        if self.plain:
            if not (end and self.finished):
                self._line(done, total, postfix)
            self.finished = bool(end)
            return
        self.bar.total = total
        self.bar.n = done
        if postfix:
            self.bar.set_postfix_str(postfix, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
