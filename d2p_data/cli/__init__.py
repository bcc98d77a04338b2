"""The d2p-data command line (docs/cli.md). Importing this package loads nothing: d2p-eval's
command line takes common.py from it without loading a stage.

entry.py: the console script (`d2p-data = d2p_data.cli.entry:main`); commands.py: the app and
the pipeline commands; models.py: `d2p-data models`; stages.py: one command per stage;
output.py: what the commands print; options.py: stage options as flags; common.py: what
d2p-eval's command line shares.
"""
