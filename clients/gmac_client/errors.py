"""Exceptions raised by the GMAC client."""

from __future__ import annotations


class GmacError(Exception):
    """An error answer of the service, or a failure to reach it.

    ``status_code`` is the HTTP status of the answer (``0`` for connection failures, timeouts and
    arguments refused before sending), ``message`` the service's ``detail`` (or the client's own
    explanation).
    """

    def __init__(self, status_code: int, message: str) -> None:
        super().__init__(status_code, message)
        self.status_code: int = int(status_code)
        self.message: str = str(message)

    def __str__(self) -> str:
        return f"[{self.status_code}] {self.message}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.status_code!r}, {self.message!r})"


class GmacArgumentError(GmacError, ValueError):
    """An argument refused by the client before anything was sent (``status_code`` is 0).

    The message names the argument at fault and what was expected.
    """

    def __init__(self, message: str) -> None:
        super().__init__(0, message)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.message!r})"

    def __reduce__(self) -> tuple[type[GmacArgumentError], tuple[str]]:
        return (type(self), (self.message,))


class BatchFailedError(GmacError):
    """``wait`` saw a batch this client sent (or, without one, a batch sent after the wait began)
    fail: ``batch`` is its status, with the service's ``error`` (``status_code`` is 0: the answer
    itself was fine)."""

    def __init__(self, rig_id: str, batch: object, index: int, error: str | None) -> None:
        super().__init__(0, f"wait: batch {index} of rig {rig_id!r} failed: {error or 'no reason given'}")
        self.batch = batch
