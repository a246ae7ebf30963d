"""``python -m pm_bag info|recover <bag>``: see :mod:`pm_bag.cli`."""

import sys

from .cli import main

if __name__ == "__main__":  # importing the module (as a check of imports does) runs nothing
    sys.exit(main())
