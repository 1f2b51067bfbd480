"""``python -m hapbridge.cli``: the same as the ``hapbridge`` console script."""

import sys

from hapbridge.cli import main

sys.exit(main())
