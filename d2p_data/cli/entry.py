"""The d2p-data console script. Ctrl-C while the command line is still loading (numpy,
pycolmap, typer) leaves at once, without a traceback of the import that was running: nothing
has been written yet. The handler is installed before the app is imported, which is why the
import below comes after it; common.run gives way to the ordinary handler once a command runs.
"""

import os
import signal


def _quiet_interrupt(signum, frame) -> None:
    os.write(2, b"interrupted\n")
    os._exit(130)


signal.signal(signal.SIGINT, _quiet_interrupt)

from .commands import main  # noqa: E402  (after the handler: see the docstring)

__all__ = ["main"]
