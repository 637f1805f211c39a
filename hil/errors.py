"""User-facing errors of the ``hil`` command: printed as one line, never as a traceback."""


class UserError(Exception):
    """Something the user asked for cannot be done; the message says what to do instead.

    ``exit_code`` is the process exit status ``hil`` ends with (2 for bad usage, 1 for a
    run that failed).
    """

    def __init__(self, message: str, exit_code: int = 2) -> None:
        super().__init__(message)
        self.exit_code = exit_code
