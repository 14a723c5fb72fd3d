"""Progress reporting shared by the pipeline's long stages.

Long work takes `progress(fraction, message)` and may raise `Cancelled` from it; the
terminal shows a bar (`TerminalProgress`), Blender shows `wm.progress_*`, tests pass
`None` (see `call`).
"""

import sys
import time


def call(progress, fraction, message=""):
    """Report to `progress` if one was given."""
    if progress is not None:
        progress(fraction, message)


class TerminalProgress:
    """A one-line progress bar on stderr; silent when `quiet`."""

    def __init__(self, label, quiet=False, stream=None, width=30):
        self.label = label
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.width = width
        self.start = time.perf_counter()
        self._last = -1.0

    def __call__(self, fraction, message=""):
        if self.quiet:
            return
        fraction = min(max(float(fraction), 0.0), 1.0)
        now = time.perf_counter()
        if fraction < 1.0 and now - self._last < 0.1:
            return
        self._last = now
        filled = int(round(self.width * fraction))
        bar = "#" * filled + "-" * (self.width - filled)
        line = f"\r{self.label} [{bar}] {100 * fraction:5.1f}% {now - self.start:6.1f}s {message}"
        self.stream.write(line[:120].ljust(120))
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()
