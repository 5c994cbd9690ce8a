"""The one exception type the CLI turns into a one-line message and exit status 2."""


class UserError(Exception):
    """Bad input from the user: a config value, a model file, a scenario name.

    The message is a single line meant for a person; the CLI prints it without a traceback.
    """


class RunDiverged(RuntimeError):
    """The closed loop produced a non-finite state or command; data up to that point is kept."""
