"""``python -m dzc``: the same as the ``dzc`` command."""
from .cli import console_main

console_main()
