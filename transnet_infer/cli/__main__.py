"""``python -m transnet_infer.cli``: the same as the ``transnet-infer`` command."""

import sys

from . import main

sys.exit(main())
