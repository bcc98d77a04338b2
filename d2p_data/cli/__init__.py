"""The d2p-data command line (entry point `d2p-data = d2p_data.cli:main`); docs/cli.md.

commands.py: the app and the pipeline commands; models.py: `d2p-data models`; stages.py: one
command per stage; output.py: what the commands print; options.py: stage options as flags;
common.py: what d2p-eval's command line shares. The app is built on first use, so importing
`d2p_data.cli.common` (as d2p-eval does) loads no stage.
"""

import os as _os
import signal as _signal


def _quiet_interrupt(signum, frame) -> None:
    # Ctrl-C while the command line is still loading (numpy, pycolmap, typer): nothing has
    # been written yet, so leave at once, without a traceback of the import that was running.
    _os.write(2, b"interrupted\n")
    _os._exit(130)


def main() -> None:
    _signal.signal(_signal.SIGINT, _quiet_interrupt)
    from .commands import main as run_commands

    run_commands()


def __getattr__(name: str):
    if name == "app":
        from .commands import app

        return app
    raise AttributeError(name)
