"""The coordinator's exceptions, one module for the package (solver input errors so far)."""


class SolveError(ValueError):
    """Bad solver input (unknown method, inconsistent problem)."""
