"""The one exception type for bad user input.

`ValidationError` (a `ValueError`) is raised for a value outside its allowed range, an unknown
name or a malformed option; its message names the parameter and the allowed range. The
``flexarm`` CLI prints it as one line and exits with status 2; any other exception is an
internal error and propagates with its traceback.
"""


class ValidationError(ValueError):
    """Bad user input; the message names the parameter and what is allowed."""
