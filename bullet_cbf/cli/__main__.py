"""``python -m bullet_cbf.cli``: the same command as ``bullet-cbf``."""

import sys

from bullet_cbf.cli import main

sys.exit(main())
