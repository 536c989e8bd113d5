"""The project's error types: problems a user can fix, reported as one message without a traceback.

Every entry point (``handpose.train``, ``handpose.evaluate``, ``handpose.export``, ``handpose.data.inspect``) catches
:class:`HandposeError` and prints ``error: <message>`` alone (the traceback only with ``verbose=true`` /
``HANDPOSE_VERBOSE=1``), exiting with status 2. A message names the key or file at fault, what was expected and what
to do. Each type is also a ``ValueError`` so callers that catch ``ValueError`` keep working.
"""

from __future__ import annotations


class HandposeError(Exception):
    """A problem with the user's input (config, files, data) that the message tells them how to fix."""


class ConfigError(HandposeError, ValueError):
    """A configuration key has a wrong type, an out-of-range or unknown value, or is unknown itself."""


class InputFileError(HandposeError, ValueError):
    """A file the user pointed to (checkpoint, image, annotation) is missing, unreadable or of the wrong kind."""


#: Exit status of an entry point stopped by a :class:`HandposeError` (argparse uses 2 for usage errors too).
USER_ERROR_EXIT = 2
