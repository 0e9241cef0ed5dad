"""The one exception type a stage raises for bad input.

The CLI turns a :class:`MoreError` into a single ``more: error: ...`` line on
stderr and a non-zero exit; any other exception is a bug and keeps its traceback.
"""


class MoreError(Exception):
    """Bad input or an unusable file: the message names the input and the fault."""
