"""canflock.cli: the ``canflock`` command. argparse and printing only; nothing imports it.

``canflock.cli.main`` builds the parser from one module per subcommand (each with
``add_subparser``); ``python -m canflock.cli`` is the same command.
"""
