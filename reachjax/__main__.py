import sys
import warnings

from reachjax.cli import main


def _one_line(message, category, filename, lineno, line=None) -> str:
    """Warnings on the command line read like its errors: one ``warning:`` line."""
    return f"warning: {message}\n"


warnings.formatwarning = _one_line
sys.exit(main())
