"""``python -m benchmarks.paper NAME ...`` (see :mod:`benchmarks.paper`)."""

import sys

from .cli import main

sys.exit(main())
