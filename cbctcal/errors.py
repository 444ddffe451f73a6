"""The exception a user can cause: the CLI prints its message as one line and exits 2."""


class CbctcalError(Exception):
    """An error in the user's input (a file, a flag, a phantom): reported without a traceback."""


def one_line(e: BaseException) -> str:
    """The first line of an exception's message (its type name when it has none), for wrapping a
    library's error into a one-line :class:`CbctcalError`.

    Parameters
    ----------
    e : BaseException
        The exception (any kind: h5py's, numpy's, the OS's).

    Returns
    -------
    str
        Its message's first non-blank line, stripped; ``type(e).__name__`` for an empty message.
    """
    s = str(e).strip().splitlines()
    return s[0] if s else type(e).__name__


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived (the CLI raises it from its signal handler). A BaseException, so
    that no ``except Exception`` swallows it: it unwinds like KeyboardInterrupt, removing the
    temporary files of unfinished outputs on the way; the CLI then exits 128 + the signal number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum
