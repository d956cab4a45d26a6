"""``python -m canflock.cli``: the ``canflock`` command."""

import sys

from canflock.cli.main import main

sys.exit(main())
