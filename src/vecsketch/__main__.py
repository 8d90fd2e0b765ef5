"""``python -m vecsketch``: the same as the ``vecsketch`` command."""

import sys

from vecsketch.cli import main

sys.exit(main())
