"""One module per ``palletd`` subcommand, each with ``add_parser`` and ``run``.

Keeping each command in its own module keeps ``cli.py`` a short table and lets
a reader find ``palletd sim`` in ``commands/sim.py``.
"""
