"""``python -m glfeat_service [flags]``: the same as ``glfeat serve [flags]``."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
