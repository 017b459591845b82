"""``python -m cr_opt``: the same as the ``cr-opt`` command."""

import sys

from cr_opt.cli import main

sys.exit(main())
