"""``python -m pm_bag info|recover <bag>``: see :mod:`pm_bag.cli`."""

import sys

from .cli import main

sys.exit(main())
