"""``python -m dzc``: the same as the ``dzc`` command."""
import sys

from .cli import main

sys.exit(main())
