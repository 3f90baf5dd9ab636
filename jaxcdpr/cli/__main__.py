"""``python -m jaxcdpr.cli``: the same as the ``jaxcdpr`` console script."""

import sys

from jaxcdpr.cli import main

sys.exit(main())
