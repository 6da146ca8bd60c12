"""``python -m nldamp.cli``: the ``nldamp`` command."""

import sys

from nldamp.cli import main

if __name__ == "__main__":  # (not when imported, e.g. by the docs' autodoc)
    sys.exit(main())
