"""Errors of a user's scene, in a leaf module: the runner and the CLI name them without importing
the scene machinery (and :mod:`fftmre.scene` re-exports them)."""
from __future__ import annotations


class SceneError(ValueError):
    """A scene that cannot be run. ``problems`` lists (key, line, message); ``line`` may be None."""

    def __init__(self, problems, file=None):
        self.problems = list(problems)
        self.file = file
        self.key = self.problems[0][0] if self.problems else None
        self.line = self.problems[0][1] if self.problems else None
        super().__init__("\n".join(self._format(p) for p in self.problems))

    def _format(self, problem):
        key, line, msg = problem
        where = str(self.file) if self.file else "scene"
        if line is not None:
            where += f":{line}"
        return f"{where}: {key}: {msg}" if key else f"{where}: {msg}"
