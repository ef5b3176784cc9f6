"""The two kinds of failure the CLI distinguishes (exit codes 2 and 1)."""


class BadInput(Exception):
    """Invalid user input: exit code 2, one line naming file, key and value, no traceback."""

    def __init__(self, message: str, *, file=None, key: str | None = None, value=None):
        self.file, self.key, self.value = file, key, value
        where = f"{file}: " if file is not None else ""
        what = f"{key} = {value!r}: " if key is not None else ""
        super().__init__(f"{where}{what}{message}")


def not_a_file(path) -> str | None:
    """Why ``path`` cannot be read as a file ("is a directory", "does not exist"), or None."""
    if path.is_file():
        return None
    return "is a directory" if path.is_dir() else "does not exist"


class EngineError(Exception):
    """An engine crashed, timed out or produced unusable output: exit code 1, log tail shown."""

    def __init__(self, message: str, log_tail: str = ""):
        self.log_tail = log_tail
        super().__init__(message)
