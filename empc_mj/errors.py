"""The exceptions the CLI turns into one line: bad input (exit 2), a run that diverged (1) or was
stopped by a signal (128 + its number)."""


class UserError(Exception):
    """Bad input from the user: a config value, a model file, a scenario name.

    The message is a single line meant for a person; the CLI prints it without a traceback.
    """


class RunDiverged(RuntimeError):
    """The closed loop produced a non-finite state or command; data up to that point is kept."""


class RunInterrupted(RuntimeError):
    """A signal (Ctrl-C, SIGTERM, SIGHUP) stopped the run; its outputs so far are written.

    The CLI exits with 128 + the signal's number, as a shell reports a process it stopped.
    """

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum = int(signum)

    @property
    def exit_status(self) -> int:
        return 128 + self.signum
