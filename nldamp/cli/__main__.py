"""``python -m nldamp.cli``: the ``nldamp`` command."""

import sys

from nldamp.cli import main

sys.exit(main())
