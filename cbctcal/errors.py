"""The exception a user can cause: the CLI prints its message as one line and exits 2."""


class CbctcalError(Exception):
    """An error in the user's input (a file, a flag, a phantom): reported without a traceback."""
