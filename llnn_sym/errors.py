"""Errors that a user can act on. The CLI prints them as one line, never a traceback."""


class UserError(ValueError):
    """Bad input from the user: a file, field or argument that is not what was expected."""


class DatasetError(UserError):
    """A dataset file that is missing, malformed or inconsistent."""


class ConfigError(UserError):
    """A configuration file or ``--set`` override that is not valid."""


class ModelFolderError(UserError):
    """A run or ROM folder with a missing or corrupted file."""


class IntegrationError(UserError):
    """A time integration that did not converge or left the finite numbers (reduce the step,
    the load or the initial amplitude)."""
