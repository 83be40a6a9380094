"""The error every scenario module raises: its own module, below all of them, so that any can raise it."""


class ScenarioError(ValueError):
    """A scenario file or value that cannot be used; the message names the field."""
