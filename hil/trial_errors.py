"""The trial manager's errors (each carries the HTTP status the server answers
with) and the trial states clients see."""
from __future__ import annotations

FINAL_STATES = ("finished", "stopped", "estopped", "failed", "aborted")


def displayed_state(row_state: str, live_state: str | None) -> str:
    """A trial's state for clients: the stored row's once it is final (it then
    holds the summary and error too), else the live handle's, which may be a
    step ahead ("starting").  Read ``live_state`` before the row: the handle
    changes only after its row is written."""
    return row_state if live_state is None or row_state in FINAL_STATES else live_state


class ManagerError(Exception):
    status = 400

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class NotFound(ManagerError):
    status = 404


class Conflict(ManagerError):
    status = 409


class Invalid(ManagerError):
    status = 422


class Unavailable(ManagerError):
    status = 503
