"""Peak resident memory of one piece of work (a stage), as the kernel counts it.

On Linux the process's high-water mark (VmHWM) can be reset (`/proc/self/clear_refs`, value
5, since Linux 4.0), so a stage's figure is the peak while it ran, not an earlier stage's or
scene's peak in the same process (what they left resident still counts). Where that is not
possible, no figure is given rather than a process-long maximum that would read as the stage's.
"""

from __future__ import annotations

from pathlib import Path

_CLEAR_REFS = Path("/proc/self/clear_refs")
_STATUS = Path("/proc/self/status")


def reset_peak() -> bool:
    """Start a new peak-memory window; False where the platform cannot."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def peak_rss_mb() -> float | None:
    """The resident-memory high-water mark (MiB) since reset_peak, or None."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024  # kB
    except (OSError, ValueError, IndexError):
        return None
    return None
