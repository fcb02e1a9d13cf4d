"""How the commands report bad input.

A library error that means "this input is wrong" (missing file, wrong format, ids or horizons
that do not match) becomes one line ``imr <cmd>: error: <message>`` on stderr and exit code 2,
with no traceback; the library messages already name the file and say what to do. Anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys

EXIT_BAD_INPUT = 2


# ValueError covers PredictionFormatError, EvaluationError, SubmissionError, SceneError,
# CacheError, ConfigError, PredictError; OSError covers missing / unreadable files.
USER_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, KeyError, IndexError)


def fail(command: str, error: BaseException | str) -> int:
    """Print ``imr <command>: error: <message>`` to stderr; returns `EXIT_BAD_INPUT`."""
    if isinstance(error, KeyError) and error.args:
        message = str(error.args[0])  # str(KeyError) adds quotes
    elif isinstance(error, OSError) and error.filename and str(error.filename) not in str(error):
        message = f"{error.filename}: {error.strerror or error}"
    else:
        message = str(error) or type(error).__name__
    print(f"imr {command}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT
