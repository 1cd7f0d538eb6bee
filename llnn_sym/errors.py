"""Errors that a user can act on. The CLI prints them as one line, never a traceback."""


class UserError(ValueError):
    """Bad input from the user: a file, field or argument that is not what was expected."""


class DatasetError(UserError):
    """A dataset file that is missing, malformed or inconsistent."""


class ConfigError(UserError):
    """A configuration file or ``--set`` override that is not valid."""


class ModelFolderError(UserError):
    """A run or ROM folder with a missing or corrupted file."""


class SimulationError(UserError):
    """An integration that could not finish: a non-finite state (a model that blows up),
    an integrator failure, or a step, time or size budget spent."""


class CompilerMissingError(UserError):
    """C code must be compiled (a ROM folder's library, rebuilt locally) and no C compiler exists."""
