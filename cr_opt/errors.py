"""One error type for bad input: it names the source (file), the field and the fix."""

from __future__ import annotations


class InputError(ValueError):
    """An input file or dict is invalid. ``str(e)`` is ``"<source>: <field>: <problem> (fix: <fix>)"``."""

    def __init__(self, source: str, field: str, problem: str, fix: str = ""):
        self.source, self.field, self.problem, self.fix = source, field, problem, fix
        msg = f"{source}: {field}: {problem}"
        if fix:
            msg += f" (fix: {fix})"
        super().__init__(msg)
