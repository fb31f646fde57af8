"""``python -m vep_torchrl.cli``: the ``vep`` command."""

import sys

from . import main

sys.exit(main())
