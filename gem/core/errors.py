"""The two kinds of failure the CLI distinguishes (exit codes 2 and 1)."""


class BadInput(Exception):
    """Invalid user input: exit code 2, one line naming file, key and value, no traceback."""

    def __init__(self, message: str, *, file=None, key: str | None = None, value=None):
        self.file, self.key, self.value = file, key, value
        where = f"{file}: " if file is not None else ""
        what = f"{key} = {value!r}: " if key is not None else ""
        super().__init__(f"{where}{what}{message}")


class EngineError(Exception):
    """An engine crashed, timed out or produced unusable output: exit code 1, log tail shown."""

    def __init__(self, message: str, log_tail: str = ""):
        self.log_tail = log_tail
        super().__init__(message)
