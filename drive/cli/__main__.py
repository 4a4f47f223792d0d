"""``python -m drive.cli``: the ``amdrive`` command."""

import sys

from drive.cli import main

sys.exit(main())
