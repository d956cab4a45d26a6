"""``python -m canflock``: the ``canflock`` command (this folder is the top of the namespace
package ``canflock``: it holds nothing else, so that the packages stay independent)."""

import sys

from canflock.cli.main import main

sys.exit(main())
