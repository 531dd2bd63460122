"""The one exception type of fieldloc: a registered code (fieldloc.matching.codes) plus a message that names the
input."""

from fieldloc.matching.codes import Code


class FieldlocError(Exception):
    """An error a user can act on: `code` is stable (e.g. MAP_EMPTY), `message` names the file or input."""

    def __init__(self, code: str, message: str):
        if code not in Code.__members__:  # a new code is registered, with its meaning, before it is raised
            raise ValueError(f"error code {code!r} is not in the registry (fieldloc.matching.codes)")
        super().__init__(f"{code}: {message}")
        self.code = Code(code)
        self.message = message
