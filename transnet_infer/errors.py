"""The library's exceptions: one base class, one subclass per kind of failure.

Every message names the argument, file or field that was wrong and what was wrong with it.
"""

from __future__ import annotations

# Exit status of every command (docs/CLI.md): success; some frame (predict) or verification
# (check) failed; usage or setup error; interrupted (128 + SIGINT).
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class TransNetError(Exception):
    """Base class of every error raised by transnet_infer."""


class InputError(TransNetError, ValueError):
    """An argument given to the library is unusable.

    Attributes
    ----------
    argument : str
        Name of the offending argument (``"depth"``, ``"K"``, ``"masks[2]"``, ...).
    """

    def __init__(self, argument: str, problem: str):
        self.argument = argument
        self.problem = problem
        super().__init__(f"{argument}: {problem}")


class ModelError(TransNetError):
    """A model folder, manifest or graph is missing, malformed or does not match its manifest."""

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class DatasetError(TransNetError):
    """A dataset file is missing, unreadable or holds a wrong value.

    Attributes
    ----------
    path : str
        The file (or folder) at fault.
    field : str or None
        The field inside it, for structured files (``"poses"``, ``"factor_depth"``, ...).
    """

    def __init__(self, path: object, problem: str, field: str | None = None):
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path} [{field}]" if field else self.path
        super().__init__(f"{where}: {problem}")


class OutputError(TransNetError):
    """An output file or folder cannot be written: not a folder, read-only, disk full, ...

    Unlike a frame's DatasetError it stops a ``predict`` run: every later frame would fail alike.

    Attributes
    ----------
    path : str
        The file or folder that could not be written.
    """

    def __init__(self, path: object, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        # Rebuilt from both arguments, so that it crosses the boundary of a worker process intact.
        return type(self), (self.path, self.problem)


class MissingDependencyError(TransNetError, ImportError):
    """An optional dependency is needed for this feature; the message names the extra to install."""

    def __init__(self, module: str, extra: str, feature: str):
        self.module = module
        self.extra = extra
        super().__init__(
            f"{feature} needs the '{module}' package: pip install 'transnet-infer[{extra}]'"
        )
