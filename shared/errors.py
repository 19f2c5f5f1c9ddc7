"""Every exception the pure domain raises, in one place.

- `ValidationError`: a task, robot, fleet spec, map or instance that breaks the model's rules; the message
  names the field and says why (raised on construction and when files or messages are loaded).
- `WireError`: a payload that is not a valid message of the expected kind (shared/wire.py).
- `PlanRejected`: the independent verifier refused a plan (shared/verify.py); it must not be published.
"""

from __future__ import annotations

from typing import Protocol

__all__ = ["PlanRejected", "SpecError", "ValidationError", "WireError"]


class ValidationError(ValueError):
    """A task, robot or instance that breaks the model's rules; the message says which field and why."""


class SpecError(ValidationError):
    """A fleet spec with one or more errors; `errors` lists each one, naming its robot and field."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("; ".join(errors))
        self.errors = errors


class WireError(ValueError):
    """A payload that is not a valid message of the expected kind."""


class _Findings(Protocol):
    """What a verdict offers an exception (shared.verify.Verdict): the errors it found."""

    @property
    def errors(self) -> list[str]: ...


class PlanRejected(RuntimeError):
    """A solver produced a plan that the verifier refused; the plan must not be published.

    Attributes:
        verdict: the verifier's `Verdict`, with every error it found.
    """

    def __init__(self, verdict: _Findings) -> None:
        super().__init__("plan failed verification: " + "; ".join(verdict.errors[:5]))
        self.verdict = verdict
