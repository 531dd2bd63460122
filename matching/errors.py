"""The one exception type of fieldloc: a stable code plus a message that names the input."""


class FieldlocError(Exception):
    """An error a user can act on: `code` is stable (e.g. MAP_EMPTY), `message` names the file or input."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
