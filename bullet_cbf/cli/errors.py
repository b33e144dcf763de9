"""The one kind of error the command line reports as the user's: one line, exit status 2."""

USAGE_ERROR = 2


class UserError(Exception):
    """An error in the user's input: printed as one line, exit status 2."""
